"""The perspective-sensor block that the XML-form integrator tests share."""
from __future__ import annotations


def sensor_xml(origin, fov: float, resolution: int, sampler: str = "independent", spp: int = 1) -> str:
    """A ``<sensor>`` looking from ``origin`` at the origin, y up, with a box-filtered HDR film."""
    o = ", ".join(map(str, origin))
    return f"""<sensor type="perspective">
        <float name="fov" value="{fov}"/>
        <transform name="to_world"><lookat origin="{o}" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="{sampler}"><integer name="sample_count" value="{spp}"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{resolution}"/><integer name="height" value="{resolution}"/>
            <rfilter type="box"/></film>
    </sensor>"""
