<?xml version="1.0" encoding="utf-8"?>
<!--
  shield_patch.xml: a wider, realistic patch of the shield seen obliquely: 7 x 5 cells of the
  paper's lattice (a = 133 um, hemispherical dips r = 44 um) with the dip centres jittered (up to
  4 um) and radii (+-2 um), and a random corrugation of the flat part (RMS 2.5 um, correlation
  length 25 um, peak-to-valley 18.6 um: the paper's "bumpy" 10-20 um), all under the paper's
  12-layer mirror (scenes/make_meshes.py builds shield_7x5.ply).

  Default setup: the paper's 45-degree specular geometry (Fig. 9) as an image: the camera 45 deg
  off the normal on the -x side, a light of 12 deg angular radius in the specular direction on
  +x. The flat parts mirror the light with the 45-degree Bragg band (~470 nm, blue; patchy where
  the bumps tilt them away), while paths reflected twice inside the dips at lower local incidence
  (Eq. 4: gamma = pi/4 - theta/2) carry the long-wavelength sideband (Eq. 5, ~550 nm): the
  "reverse" iridescence, yellow-green glints in blue surroundings. Try view_polar_deg /
  light_polar_deg = 15 for the paper's Fig. 8 geometry.

  Units: micrometres, nm, degrees. Azimuth 0 is +x.
-->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="512"/>
    <default name="height" value="384"/>
    <!-- the camera: polar angle from the normal, azimuth, distance from the origin, and the
         horizontal field of view -->
    <default name="view_polar_deg" value="45"/>
    <default name="view_azimuth_deg" value="180"/>
    <default name="camera_distance_um" value="2500"/>
    <default name="fov_deg" value="16"/>
    <!-- the light: a disk of uniform spectral radiance 1, angular radius
         atan(light_radius_um / light_distance_um) (2.13e4 / 1e5 -> 12 deg) -->
    <default name="light_polar_deg" value="45"/>
    <default name="light_azimuth_deg" value="0"/>
    <default name="light_distance_um" value="100000"/>
    <default name="light_radius_um" value="21256"/>
    <!-- thickness of every layer of the mirror [nm]: 95, the SEM's value for the insect
         (Sec. IV, Fig. 5); the paper's Sec. V simulation (and calidea spectrum) uses 90 -->
    <default name="layer_thickness_nm" value="95"/>
    <default name="max_depth" value="16"/>
    <default name="mesh" value="shield_7x5.ply"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
        <!-- deterministic paths (delta BSDF, one lobe): no Russian roulette -->
        <integer name="rr_depth" value="1000"/>
    </integrator>

    <!-- a perspective camera on the view direction: first straight above the origin (image up
         = -x), then tilted about +y by the polar angle (to +x), then turned about +z by the
         azimuth (default 180: on -x) -->
    <sensor type="perspective">
        <float name="fov" value="$fov_deg"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="10"/>
        <float name="far_clip" value="20000"/>
        <transform name="to_world">
            <lookat origin="0, 0, $camera_distance_um" target="0, 0, 0" up="-1, 0, 0"/>
            <rotate y="1" angle="$view_polar_deg"/>
            <rotate z="1" angle="$view_azimuth_deg"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <!-- replaced by a specfilm in calidea_mi.render (see microscope.xml) -->
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <!-- the paper's 12-layer chitin mirror; transmission off: the cuticle under it is dark and
         the mesh a one-sided sheet (see microscope.xml) -->
    <bsdf type="multilayer" id="chitin_mirror">
        <float name="layer_0_index" value="1.56"/>
        <float name="layer_0_thickness_nm" value="$layer_thickness_nm"/>
        <float name="layer_1_index" value="1.40"/>
        <float name="layer_1_thickness_nm" value="$layer_thickness_nm"/>
        <integer name="repeat" value="6"/>
        <float name="ext_ior" value="1.0"/>
        <float name="int_ior" value="1.56"/>
        <boolean name="transmission" value="false"/>
    </bsdf>

    <shape type="ply" id="shield">
        <string name="filename" value="$mesh"/>
        <boolean name="face_normals" value="false"/>
        <ref id="chitin_mirror"/>
    </shape>

    <shape type="disk" id="light">
        <transform name="to_world">
            <scale value="$light_radius_um"/>
            <rotate x="1" angle="180"/>
            <translate z="$light_distance_um"/>
            <rotate y="1" angle="$light_polar_deg"/>
            <rotate z="1" angle="$light_azimuth_deg"/>
        </transform>
        <emitter type="area">
            <spectrum name="radiance" type="uniform">
                <float name="value" value="1"/>
            </spectrum>
        </emitter>
    </shape>
</scene>
