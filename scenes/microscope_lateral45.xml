<?xml version="1.0" encoding="utf-8"?>
<!--
  microscope_lateral45.xml: the same dimpled patch and microscope as microscope.xml, lit from
  45 degrees on one side (paper, Fig. 3: "using a lateral (45 deg) illumination (source on the
  right). The surface appears to be imprinted by hemispherical dips which appear as blue disks,
  with a yellow spot at the center. The flat surface between the wells is brightly yellow.").

  FIG. 3 AS THE PAPER DESCRIBES IT: render with the bumpy, jittered cuticle,
      calidea render microscope_lateral45 -D mesh=shield_7x5.ply -D half_width_um=100 -o fig3.exr
  (yellow-green spot at each dip's centre, bluer disk, bright yellow-green ground; measured by
  tests/test_microscope_aperture.py). The default mesh, dimples_5x5.ply, is the smooth model
  (perfect hemispheres, flat ground) that notebook 02 analyses: there the ground stays dark and
  each dip shows a spot and two arcs, as explained below.

  What the model predicts for a vertical viewer and a light at 45 degrees (azimuth 0: +x):
  * inside a dip, one reflection reaches the camera where the normal bisects the view and the
    light, tilted by 22.5 deg: a spot at rho = R sin(22.5 deg) ~ 17 um from the centre, on the
    side away from the light (there the sphere's normal leans towards it), local incidence
    22.5 deg, the Bragg band slightly blue-shifted (~520 nm: yellow-green). Two reflections
    in the plane of incidence at 33.75 deg and 56.25 deg local incidence (the 45-deg analogue
    of Eq. 4) bring the light back up with shorter-wavelength bands squared: the blue of the
    disk.
  A vertical camera ray stays in the meridional plane of its dip (every sphere normal on that
  plane points at the axis), so it leaves with the azimuth of its entry point (or the opposite):
  only points near the dip's diameter along the light's azimuth can return the light. The smooth
  model therefore shows a yellow-green spot and two arcs along that diameter (bluish green on the
  light's side, 33.75 deg; blue-violet opposite, 56.25 deg), not the paper's full blue disk,
  which needs light arriving from many azimuths (a broad or ring illuminator, the objective's
  aperture, the real dips' irregular shapes).
  * the flat ground mirrors the 45-degree light away from the objective: in this smooth model
    it stays dark. The paper's "brightly yellow" ground comes from its bumps (10-20 um) and the
    roughness of the real cuticle, which tilt facets by ~22 deg towards the objective: set
    mesh=shield_7x5.ply (corrugated, jittered dips) to see bright patches appear on the ground.

  * the objective's aperture (numerical_aperture, default 0.3: a x10 / 0.3 objective, the
    plugin telecentric) collects each point's light within asin(0.3) = 17.5 deg of the vertical:
    more paths of the dip reach it, and with mesh=shield_7x5.ply (the bumpy, jittered cuticle)
    the picture is the paper's Fig. 3 as described: a yellow-green spot at the dip centre
    (~560 nm), bluer light over the disk (~500 nm), a yellow-green ground brighter than the
    disk (tests/test_microscope_aperture.py measures these).

  Units: micrometres, nm, degrees.
-->
<scene version="3.0.0">
    <!-- samples per pixel -->
    <default name="spp" value="64"/>
    <!-- image size [pixels] -->
    <default name="width" value="512"/>
    <default name="height" value="512"/>
    <!-- half the width of the field of view [um] (200: 3 cells of a = 133 um across, centred
         on a dip; the mesh has 5 x 5 cells, so rays leaving the view still find neighbours) -->
    <default name="half_width_um" value="200"/>
    <!-- the objective's numerical aperture: a x10 / 0.3 objective; the 45-degree light comes from outside it (lateral).
         0 gives a single viewing direction per pixel (an orthographic camera) -->
    <default name="numerical_aperture" value="0.3"/>
    <!-- the light: a disk emitter (uniform spectral radiance 1) at light_distance_um from the
         origin, its centre light_polar_deg off the normal, towards azimuth light_azimuth_deg
         (0: +x), of radius light_radius_um; angular radius delta = atan(radius / distance):
         3.64e4 / 1e5 -> 20 deg: a broader lamp than microscope.xml's epi-illuminator
         (10 deg), so that the double-reflection arcs on both sides of each dip show;
         1.76e4 -> 10 deg, 8.75e3 -> 5 deg -->
    <default name="light_polar_deg" value="45"/>
    <default name="light_azimuth_deg" value="0"/>
    <default name="light_distance_um" value="100000"/>
    <default name="light_radius_um" value="36397"/>
    <!-- longest path (camera ray + bounces); rays may bounce many times in a hemisphere -->
    <!-- thickness of every layer of the mirror [nm]: 95, the SEM's value for the insect
         (Sec. IV, Fig. 5); the paper's Sec. V simulation (and calidea spectrum) uses 90 -->
    <default name="layer_thickness_nm" value="95"/>
    <default name="max_depth" value="16"/>
    <!-- the mesh (PLY next to this file, from scenes/make_meshes.py) -->
    <default name="mesh" value="dimples_5x5.ply"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
        <!-- no Russian roulette: paths are deterministic (a delta BSDF, one lobe), so RR would
             only add noise -->
        <integer name="rr_depth" value="1000"/>
    </integrator>

    <!-- the microscope: a telecentric objective (plugins/telecentric.py) straight above the
         dip at the origin, focused on the flat surface (z = 0); local x spans [-1, 1] ->
         [-half_width_um, half_width_um]. Each pixel collects the directions within asin(NA) of
         the vertical (numerical_aperture = 0: a single direction, Mitsuba's orthographic) -->
    <sensor type="telecentric">
        <float name="numerical_aperture" value="$numerical_aperture"/>
        <float name="focus_distance" value="500"/>
        <float name="near_clip" value="1"/>
        <float name="far_clip" value="10000"/>
        <transform name="to_world">
            <scale x="$half_width_um" y="$half_width_um" z="1"/>
            <lookat origin="0, 0, 500" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <!-- Mitsuba's own RGB film. calidea_mi.render replaces it with a specfilm of narrow
             bands and converts the spectra with calidea_mi.color (D65 white); an hdrfilm in a
             spectral variant shows the scene under the equal-energy light itself -->
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <!-- The paper's 12-layer chitin mirror (Sec. V): 12 x 90 nm, n = 1.56 / 1.40, air outside,
         substrate 1.56. transmission = false: the light refracted into the cuticle is absorbed
         there (the exocuticle below the mirror is dark, and this mesh is a one-sided sheet, so
         a transmitted ray would wander under it and come out through other dips: light the
         real, opaque cuticle never returns). Dropping the lobe also removes its noise. -->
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

    <shape type="ply" id="dimples">
        <string name="filename" value="$mesh"/>
        <!-- the file carries the exact smooth normals -->
        <boolean name="face_normals" value="false"/>
        <ref id="chitin_mirror"/>
    </shape>

    <!-- the light: a disk facing the origin. Uniform spectral radiance 1 (not an RGB/float
         value, which a spectral variant would turn into D65): the rendered radiance is then
         the reflection factor itself, and colours come from the stack alone; the render API
         views those factors under D65 (a white light) when it converts them to sRGB. -->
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
