<?xml version="1.0" encoding="utf-8"?>
<!--
  The VolPack BrainSmall MRI head (128 x 128 x 84 nodes, spacing 1) as an iso-surface,
  ray cast directly by isomitsuba (no triangle mesh in between).

  Needs isomitsuba imported (it registers `isosurface` and `isodirect`), e.g.
      python -m isomitsuba.cli render scenes/brain.xml -o out/brain.exr -D iso=40
  or, in Python,  mi.load_file("scenes/brain.xml", iso=40, spp=4).

  Volume axes: x, y span the MRI slice plane (sagittal slices: the face looks towards
  -x, the top of the head is at low y), z is the slice index (ear to ear).
  to_world centres the grid at the origin, scales it to 2 units along x and y, and turns
  it upright in a z-up world, the face looking towards -y (volume -x -> world -y,
  volume -y -> world +z, volume z -> world -x: a rotation, not a mirror image).
  The camera looks at the face from the front left, slightly from above (a 3/4 view).
-->
<scene version="3.0.0">
    <default name="iso" value="35"/>
    <default name="spp" value="1"/>
    <default name="resx" value="512"/>
    <default name="resy" value="512"/>
    <default name="method" value="marmitt"/>
    <default name="normals" value="exact"/>
    <default name="traversal" value="macrocell"/>
    <default name="brick" value="2"/>
    <default name="depth" value="4"/>
    <default name="factors" value="4,4"/>
    <default name="step" value="0.5"/>
    <default name="iterations" value="3"/>
    <default name="eps" value="1e-5"/>
    <default name="shading" value="phong"/>
    <default name="shadows" value="true"/>

    <integrator type="isodirect">
        <string name="shading" value="$shading"/>
        <boolean name="shadows" value="$shadows"/>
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
            <rfilter type="box"/>
        </film>
    </sensor>

    <!-- Key light above, in front and to the camera's left; a weak directional fill -->
    <emitter type="point">
        <point name="position" x="-1.2" y="-4" z="3"/>
        <rgb name="intensity" value="25"/>
    </emitter>
    <emitter type="directional">
        <vector name="direction" x="-0.77" y="0.64" z="-0.3"/>
        <rgb name="irradiance" value="0.25"/>
    </emitter>

    <shape type="isosurface">
        <string name="filename" value="brainsmall.den"/>
        <float name="iso" value="$iso"/>
        <string name="method" value="$method"/>
        <string name="normals" value="$normals"/>
        <string name="traversal" value="$traversal"/>
        <integer name="brick" value="$brick"/>
        <!-- Used only by the traversal / method they belong to -->
        <integer name="depth" value="$depth"/>
        <string name="factors" value="$factors"/>
        <float name="step" value="$step"/>
        <integer name="iterations" value="$iterations"/>
        <float name="eps" value="$eps"/>
        <transform name="to_world">
            <translate x="-63.5" y="-63.5" z="-41.5"/>
            <scale value="0.015748"/>
            <rotate x="1" angle="-90"/>
            <rotate z="1" angle="90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.6, 0.5"/>
        </bsdf>
    </shape>
</scene>
