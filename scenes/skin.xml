<?xml version="1.0" encoding="utf-8"?>
<!--
  Two iso-surfaces of one volume, each with its own BSDF: the BrainSmall head's skin as
  glass around an opaque inner surface, path traced by isopath (refraction through the
  skin, the inner surface seen through it).

      python -m isomitsuba.cli render scenes/skin.xml -o out/skin.exr -D spp=64

  The volume is loaded once per shape (same file, two iso-values). Placement and camera
  as in brain.xml. Light: a large area light above the camera and a dim sky, so that
  paths refracted through the skin find light by BSDF sampling (a point light cannot
  be seen through a smooth dielectric).
-->
<scene version="3.0.0">
    <default name="skin" value="30"/>
    <default name="inner" value="60"/>
    <default name="spp" value="16"/>
    <default name="resx" value="512"/>
    <default name="resy" value="512"/>
    <default name="max_depth" value="12"/>

    <integrator type="isopath">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="31"/>
        <transform name="to_world">
            <lookat origin="-2.0, -2.8, 0.9" target="0, 0.05, -0.1" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
        </film>
    </sensor>

    <emitter type="constant">
        <rgb name="radiance" value="0.15"/>
    </emitter>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="1.5"/>
            <lookat origin="-1.5, -3, 3.5" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="6"/>
        </emitter>
    </shape>

    <!-- The skin: glass (index of refraction 1.4) -->
    <shape type="isosurface">
        <string name="filename" value="brainsmall.den"/>
        <float name="iso" value="$skin"/>
        <transform name="to_world">
            <translate x="-63.5" y="-63.5" z="-41.5"/>
            <scale value="0.015748"/>
            <rotate x="1" angle="-90"/>
            <rotate z="1" angle="90"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.4"/>
        </bsdf>
    </shape>

    <!-- The opaque inner surface, a higher iso-value of the same volume -->
    <shape type="isosurface">
        <string name="filename" value="brainsmall.den"/>
        <float name="iso" value="$inner"/>
        <transform name="to_world">
            <translate x="-63.5" y="-63.5" z="-41.5"/>
            <scale value="0.015748"/>
            <rotate x="1" angle="-90"/>
            <rotate z="1" angle="90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.35, 0.3"/>
        </bsdf>
    </shape>
</scene>
