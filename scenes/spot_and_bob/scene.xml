<scene version="3.0.0">
    <!-- Spot and Bob (Keenan Crane, CC0; ../shared/meshes beside the project) on a ground plane,
         under an environment light and a key light. `cm-mitsuba edit edit.json` edits Spot. -->
    <default name="spp" value="64"/>
    <default name="res" value="320"/>

    <integrator type="path">
        <integer name="max_depth" value="4"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="38"/>
        <transform name="to_world">
            <lookat origin="1.6, 1.5, 4.6" target="0.55, -0.15, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.35, 0.38, 0.45"/>
    </emitter>
    <emitter type="directional" id="key">
        <vector name="direction" value="-0.6, -1, -0.45"/>
        <rgb name="irradiance" value="2.6, 2.5, 2.3"/>
    </emitter>

    <shape type="obj" id="spot">
        <string name="filename" value="../../../shared/meshes/spot/spot_triangulated.obj"/>
        <transform name="to_world">
            <rotate y="1" angle="-20"/>
        </transform>
        <bsdf type="principled">
            <texture type="bitmap" name="base_color">
                <string name="filename" value="../../../shared/meshes/spot/spot_texture.png"/>
            </texture>
            <float name="roughness" value="0.55"/>
        </bsdf>
    </shape>

    <shape type="obj" id="bob">
        <string name="filename" value="../../../shared/meshes/bob/bob_tri.obj"/>
        <transform name="to_world">
            <scale value="0.8"/>
            <rotate y="1" angle="35"/>
            <translate value="1.55, -0.33, -0.2"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="diffuse">
                <texture type="bitmap" name="reflectance">
                    <string name="filename" value="../../../shared/meshes/bob/bob_diffuse.png"/>
                </texture>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="rectangle" id="ground">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="8"/>
            <translate value="0, -0.74, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.53, 0.5"/>
        </bsdf>
    </shape>
</scene>
