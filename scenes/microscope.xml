<?xml version="1.0" encoding="utf-8"?>
<!--
  microscope.xml: the dimpled shield of Calidea panaethiopica under a reflection microscope,
  lit from very slightly off the cuticle normal (paper, Sec. III A):

    "When illuminated by a source very slightly displaced from the cuticle normal, this
     corrugated surface shows a series of dark disks with a yellow central spot surrounded by
     an annular cloud of blue light."

  What the model predicts for this setup (and tests/test_render.py measures):
  * flat ground: mirror reflection at ~normal incidence, the stack's Bragg band (~535 nm,
    yellow-green);
  * dip centre: the bottom of a hemisphere of radius R reflects the light back up where its
    normal tilts by less than half the light's angular radius delta: a spot of radius
    ~ R sin(delta / 2) (~4 um for delta = 10 deg), yellow-green like the ground;
  * the ring at rho = R / sqrt(2) ~ 31 um: two reflections at 45 deg local incidence send the
    camera ray back up (Fig. 6, Eq. 4 with theta = 0), the 45-degree Bragg band squared
    (~470 nm, blue); three reflections at 60 deg (rho ~ 38 um) add a fainter violet ring;
  * everything else inside a dip reflects the camera ray away from the small light: the
    "dark disk".

  * the objective (plugin telecentric) has numerical_aperture = 0.174, the light's own angular
    radius (sin 10 deg: lit through the objective): the ring at R / sqrt(2) is an "annular
    cloud" a few micrometres wide, widening with the NA (its width ~ R cos 45 deg / 4 x the
    angular spread of light and objective together; tests/test_microscope_aperture.py).

  Units: micrometres (the mesh), nm (wavelengths), degrees (angles).
  Load with `import calidea_mi; mi.load_file("scenes/microscope.xml", spp=16, ...)`;
  render with `calidea render scenes/microscope.xml` (spectral, see calidea_mi/render.py).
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
    <!-- the objective's numerical aperture: the same NA as the light (sin 10 deg = 0.174: lit through the objective, Koehler; give light_radius_um = 1e5 tan(asin(NA)) with another NA).
         0 gives a single viewing direction per pixel (an orthographic camera) -->
    <default name="numerical_aperture" value="0.174"/>
    <!-- the light: a disk emitter (uniform spectral radiance 1) at light_distance_um from the
         origin, its centre light_polar_deg off the normal, towards azimuth light_azimuth_deg
         (0: +x), of radius light_radius_um; angular radius delta = atan(radius / distance):
         1.76e4 / 1e5 -> 10 deg (a microscope objective of NA ~0.17); 8.75e3 -> 5 deg -->
    <default name="light_polar_deg" value="3"/>
    <default name="light_azimuth_deg" value="0"/>
    <default name="light_distance_um" value="100000"/>
    <default name="light_radius_um" value="17633"/>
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
