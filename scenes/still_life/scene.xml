<scene version="3.0.0">
    <!-- A still life: Bob (textured, CC0) and a glossy torus (odedstein/meshes, see
         ../shared/meshes/LICENSES.md) on a table top, a sky and a warm key light.
         `cm-mitsuba edit edit.json` edits the torus. -->
    <default name="spp" value="64"/>
    <default name="res" value="320"/>

    <integrator type="path">
        <integer name="max_depth" value="4"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="36"/>
        <transform name="to_world">
            <lookat origin="0.4, 2.6, 4.4" target="0.1, -0.2, 0" up="0, 1, 0"/>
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
        <rgb name="radiance" value="0.3"/>
    </emitter>
    <emitter type="point" id="lamp">
        <point name="position" value="-2.5, 4, 2.5"/>
        <rgb name="intensity" value="30, 26, 20"/>
    </emitter>

    <bsdf type="roughplastic" id="glaze">
        <rgb name="diffuse_reflectance" value="0.12, 0.32, 0.6"/>
        <float name="alpha" value="0.06"/>
    </bsdf>

    <shape type="obj" id="torus">
        <string name="filename" value="../../../shared/meshes/od_torus/torus.obj"/>
        <transform name="to_world">
            <scale value="0.7"/>
            <translate value="-0.7, -0.575, 0.2"/>
        </transform>
        <ref id="glaze"/>
    </shape>

    <shape type="obj" id="bob">
        <string name="filename" value="../../../shared/meshes/bob/bob_tri.obj"/>
        <transform name="to_world">
            <scale value="0.75"/>
            <rotate y="1" angle="-30"/>
            <translate value="1.0, -0.37, -0.3"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="../../../shared/meshes/bob/bob_diffuse.png"/>
            </texture>
        </bsdf>
    </shape>

    <shape type="rectangle" id="table">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="6"/>
            <translate value="0, -0.75, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.35, 0.25"/>
        </bsdf>
    </shape>
</scene>
