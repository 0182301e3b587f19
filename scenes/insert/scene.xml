<scene version="3.0.0">
    <!-- Load with `import cm_mitsuba` first: it registers cm_pbr. -->
    <default name="spp" value="64"/>
    <default name="res" value="320"/>

    <integrator type="cm_pbr">
        <integer name="max_depth" value="2"/>
    </integrator>

    <sensor type="perspective" id="reference">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="2.4, 2.0, 2.8" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="constant">
        <rgb name="radiance" value="0.35"/>
    </emitter>
    <emitter type="directional">
        <vector name="direction" value="-0.5, -1, -0.7"/>
        <rgb name="irradiance" value="2.2"/>
    </emitter>

    <shape type="obj" id="object">
        <string name="filename" value="../assets/cube.obj"/>
        <bsdf type="principled">
            <texture type="bitmap" name="base_color">
                <string name="filename" value="../assets/cube.png"/>
            </texture>
            <float name="roughness" value="0.6"/>
        </bsdf>
    </shape>
</scene>
