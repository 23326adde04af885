"""Materials, Layer/Stack construction, the JSON form and input validation."""
import json
import math

import numpy as np
import pytest

from calidea_mi.optics import (Cauchy, ConstantIndex, Layer, Sellmeier, Stack, Tabulated,
                               as_material, material)


def test_chitin_is_the_papers_value():
    assert material("chitin").nk(550.0) == 1.56
    assert material("Chitin").nk([400.0, 700.0]).tolist() == [1.56, 1.56]


def test_sellmeier_catalogue_values():
    """Schott N-BK7 n_d = 1.5168 at 587.56 nm; Malitson fused silica n = 1.4585 at 589.3 nm."""
    assert material("bk7").nk(587.56).real == pytest.approx(1.5168, abs=1e-4)
    assert material("fused_silica").nk(589.3).real == pytest.approx(1.4585, abs=1e-4)
    # normal dispersion: n falls with wavelength
    n = material("bk7").nk(np.linspace(400, 800, 9)).real
    assert np.all(np.diff(n) < 0)
    with pytest.raises(ValueError, match="outside the range"):
        material("bk7").nk(250.0)


def test_cauchy_formula():
    m = Cauchy(1.5, 0.004, 0.0001)
    wl = np.array([400.0, 600.0])
    l_um = wl / 1000
    np.testing.assert_allclose(m.nk(wl).real, 1.5 + 0.004 / l_um ** 2 + 0.0001 / l_um ** 4)


def test_tabulated_csv_interpolates_and_refuses_outside(tmp_path):
    p = tmp_path / "metal.csv"
    p.write_text("wavelength_nm,n,k\n400,0.1,2.0\n500,0.2,3.0\n700,0.4,5.0\n")
    m = Tabulated.from_csv(p)
    np.testing.assert_allclose(m.nk([450.0, 600.0]), [0.15 + 2.5j, 0.3 + 4.0j])
    with pytest.raises(ValueError, match="outside the range"):
        m.nk(399.0)
    with pytest.raises(ValueError, match="outside the range"):
        m.nk([500.0, 701.0])
    # a stack with this metal refuses too, naming the material
    with pytest.raises(ValueError, match="metal"):
        Stack([Layer(m, 20)], 1.0, 1.5).reflectance(800.0, 0.0)


def test_tabulated_drjit_matches_numpy(tmp_path):
    from drjit.llvm import Float
    wl_table = np.linspace(380, 800, 15)
    m = Tabulated(wl_table, 1.3 + 0.001 * wl_table, 0.5 * np.sin(wl_table / 50) ** 2)
    wl = np.linspace(380, 800, 97)
    z = m.nk_drjit(Float(wl))
    np.testing.assert_allclose(np.asarray(z.re) + 1j * np.asarray(z.im), m.nk(wl), atol=1e-5)
    st = Stack([Layer(m, 120), Layer(1.5, 80)], 1.0, m)
    np.testing.assert_allclose(st.reflectance(wl, 30.0, backend="drjit", precision="double"),
                               st.reflectance(wl, 30.0), atol=1e-12)


def test_dispersive_stack_in_drjit_matches_numpy():
    st = Stack([Layer("bk7", 200), Layer(Cauchy(1.9, 0.02, k=0.01), 70)], 1.0, "fused_silica")
    wl = np.linspace(400, 800, 41)[:, None]
    np.testing.assert_allclose(st.reflectance(wl, [0.0, 45.0], backend="drjit", precision="double"),
                               st.reflectance(wl, [0.0, 45.0]), atol=1e-12)


def test_json_form_of_the_issue_round_trips(tmp_path):
    text = ('{"incident": 1.0, "substrate": 1.56, "layers": [{"index": 1.56, "thickness_nm": 90},'
            '{"index": [2.0, 1.0], "thickness_nm": 50}, {"material": "chitin", "thickness_nm": 90}]}')
    st = Stack.from_json(text)
    assert [l.thickness_nm for l in st.layers] == [90, 50, 90]
    assert st.layers[1].material.nk(500.0) == 2.0 + 1.0j
    assert st.layers[2].material.name == "chitin"
    p = tmp_path / "stack.json"
    st.save(p)
    back = Stack.load(p)
    assert back == st
    np.testing.assert_array_equal(back.reflectance([450.0, 550.0], 20.0), st.reflectance([450.0, 550.0], 20.0))
    assert json.loads(back.to_json()) == json.loads(st.to_json())


def test_json_repeat_and_dispersive_materials(tmp_path):
    (tmp_path / "n.csv").write_text("300,1.5,0\n900,1.6,0.1\n")
    d = {"incident": "air", "substrate": {"type": "sellmeier", "B": [1.0], "C": [0.01]},
         "layers": [{"index": 1.56, "thickness_nm": 90}, {"material": {"type": "tabulated", "csv": "n.csv"},
                                                           "thickness_nm": 90}], "repeat": 6}
    (tmp_path / "s.json").write_text(json.dumps(d))
    st = Stack.load(tmp_path / "s.json")
    assert len(st) == 12
    assert st.layers[3].material.nk(600.0) == pytest.approx(1.55 + 0.05j)
    back = Stack.from_dict(json.loads(st.to_json()), base_dir=tmp_path)
    wl = np.linspace(400, 800, 9)
    np.testing.assert_array_equal(back.reflectance(wl, 30.0), st.reflectance(wl, 30.0))


def test_json_repeat_is_refused_before_it_exhausts_memory():
    """repeat 1e8 of two layers grew past 4 GB until killed; refused before the list is built."""
    from calidea_mi.optics.stack import MAX_JSON_LAYERS
    d = {"layers": [{"index": 1.56, "thickness_nm": 90}, {"index": 1.4, "thickness_nm": 90}]}
    with pytest.raises(ValueError, match=r"'repeat' 100000000 x 2 layers makes 2e\+08 layers; at most 1,000,000"):
        Stack.from_dict({**d, "repeat": 10 ** 8})
    assert len(Stack.from_dict({**d, "repeat": MAX_JSON_LAYERS // 2})) == MAX_JSON_LAYERS
    # repeat 0 of layers given was a bare interface, with no word (as the plugins' repeat now refuses)
    with pytest.raises(ValueError, match=r"'repeat' 0 drops the 2 layer\(s\) given"):
        Stack.from_dict({**d, "repeat": 0})
    assert len(Stack.from_dict({"layers": [], "repeat": 0})) == 0


def test_periodic_and_paper_helpers():
    st = Stack.periodic([Layer(1.56, 90), Layer(1.40, 90)], 6, 1.0, 1.56)
    assert st == Stack.paper()
    assert [l.material.n for l in st.layers[:3]] == [1.56, 1.40, 1.56]
    rev = st.reversed()
    assert rev.incident == st.substrate and rev.layers[0] == st.layers[-1]


@pytest.mark.parametrize("bad,match", [
    (lambda: Layer(1.5, -1.0), "thickness_nm must be finite and >= 0, got -1.0"),
    (lambda: Layer(1.5, float("nan")), "thickness_nm must be finite"),
    (lambda: Layer(1.5, float("inf")), "thickness_nm must be finite"),
    (lambda: Layer(float("nan"), 10), "must be finite"),
    (lambda: Layer((1.5, -0.1), 10), "k must be >= 0"),
    (lambda: Layer((1.5, float("inf")), 10), "must be finite"),
    (lambda: Layer("unobtainium", 10), "unknown material 'unobtainium'"),
    (lambda: Layer(0.0, 10), "must not be 0"),
    (lambda: Stack.paper().reflectance(0.0, 10.0), "wavelength_nm must be finite and > 0 nm, got 0.0"),
    (lambda: Stack.paper().reflectance(-5.0, 10.0), "wavelength_nm"),
    (lambda: Stack.paper().reflectance(500.0, float("nan")), r"angle_deg must be in \[0, 90\] degrees, got nan"),
    (lambda: Stack.paper().reflectance(500.0, 91.0), "angle_deg"),
    (lambda: Stack.paper().reflectance(500.0, -1.0), "angle_deg"),
    (lambda: Stack.paper().reflectance(500.0, 10.0, polarization="x"), "polarization"),
    (lambda: Stack.paper().reflectance(500.0, 10.0, backend="torch"), "backend"),
    (lambda: Stack.paper().reflectance(500.0, 10.0, precision="single"), "double precision only"),
    (lambda: Stack([], (1.5, 0.1), 1.0).reflectance(500.0, 10.0), "incident medium .* absorbs"),
    (lambda: Stack.from_json("{not json"), "malformed"),
    (lambda: Stack.from_dict({"layers": [{"index": 1.5}]}), "thickness_nm"),
    (lambda: Stack.from_dict({"layers": [{"index": 1.5, "thickness_nm": 1, "colour": 2}]}), "unknown key"),
    (lambda: Stack.from_dict({"layers": [], "substrat": 1.5}), "unknown key"),
    (lambda: Stack.from_dict({"layers": [{"index": 1.5, "material": "chitin", "thickness_nm": 1}]}), "exactly one"),
    (lambda: Stack.from_dict({"layers": [{"index": 1.5, "thickness_nm": -3}]}), r"layers\[0\].*thickness_nm"),
    (lambda: as_material({"type": "plasma"}), "unknown material type"),
    (lambda: Sellmeier((1.0,), (0.25,)), "resonance"),
    (lambda: Stack.load("/nonexistent/stack.json"), "does not exist"),
])
def test_bad_input_gives_a_clear_error(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        bad()


def test_type_errors_name_the_parameter():
    with pytest.raises(TypeError, match="thickness_nm"):
        Layer(1.5, "90")
    with pytest.raises(TypeError, match="index"):
        Layer(object(), 90)
    with pytest.raises(TypeError, match="layers"):
        Stack(Layer(1.5, 90))


def test_plugin_properties_round_trip_and_one_layer_check():
    from calidea_mi.optics import material
    from calidea_mi.optics.materials import MITSUBA_IORS
    st = Stack([Layer((2.0, 0.3), 40), Layer("chitin", 90), Layer(1.4, 0)], 1.33, (1.56, 0.2))
    props = st.to_plugin_properties()
    assert props["layer_0_k"] == 0.3 and props["layer_1_index"] == 1.56 and props["int_k"] == 0.2
    assert Stack.from_plugin_properties(props) == st
    disp = Stack([Layer(Cauchy(1.5, 0.004), 100), Layer("bk7", 20)], 1.0, 1.5)
    props = disp.to_plugin_properties()
    assert list(props) == ["stack_json"]
    assert Stack.from_plugin_properties(props) == disp
    # the same layer check as the JSON form, naming the plugin parameter
    with pytest.raises(ValueError, match="layer 1 needs 'layer_1_thickness_nm'"):
        Stack.from_plugin_properties({"layer_0_index": 1.5, "layer_0_thickness_nm": 1.0, "layer_1_index": 1.4})
    with pytest.raises(ValueError, match=r"layers\[0\] needs 'thickness_nm'"):
        Stack.from_dict({"layers": [{"index": 1.5}]})
    # Mitsuba's names for the media (a constant 1.5046 for bk7), the dispersive bk7 in layers
    named = Stack.from_plugin_properties({"int_ior": "BK7", "layer_0_material": "bk7", "layer_0_thickness_nm": 5.0})
    assert named.substrate.n == pytest.approx(1.5046, abs=1e-6) and named.substrate.is_constant()
    assert named.layers[0].material == material("bk7")
    assert len(MITSUBA_IORS) == 23 and MITSUBA_IORS["diamond"] == pytest.approx(2.419, abs=1e-6)


def test_a_material_named_like_a_built_in_keeps_its_own_values_in_json():
    """A tester's ConstantIndex(1.7, name="chitin") was saved as "chitin" and came back as the
    built-in n = 1.56: R at 550 nm 0.409 against 0.772. Only the built-in itself is saved by
    name."""
    import json
    from calidea_mi.optics.materials import ConstantIndex, material
    own = Stack([Layer(ConstantIndex(1.7, name="chitin"), 90.0), Layer(1.4, 90.0)] * 6, 1.0,
                ConstantIndex(1.3, name="melanin_stavenga"))
    back = Stack.from_dict(json.loads(own.to_json()))
    np.testing.assert_allclose(back.reflectance([450.0, 550.0], 15.0), own.reflectance([450.0, 550.0], 15.0),
                               rtol=1e-12)
    assert own.to_dict()["layers"][0] == {"index": 1.7, "thickness_nm": 90.0} and own.to_dict()["substrate"] == 1.3
    built_in = Stack([Layer(material("chitin_leertouwer"), 90.0)], 1.0, material("melanin_stavenga"))
    assert built_in.to_dict() == {"incident": 1.0, "substrate": "melanin_stavenga",
                                  "layers": [{"material": "chitin_leertouwer", "thickness_nm": 90.0}]}


def test_a_cauchy_law_negative_inside_its_range_is_refused():
    """n = A + B/l^2 + C/l^4 was checked at the range's ends only: A=1, B=-1.2, C=0.3 passed and
    gave n = -0.2 at 707 nm (the solver uses n^2: silently n = 0.2). Its minimum inside the
    range (the vertex in 1/l^2) is checked too; a law positive everywhere still loads."""
    with pytest.raises(ValueError, match=r"n <= 0 in its range \(-0.2 at 707.1 nm\)"):
        Cauchy(1.0, -1.2, 0.3)
    assert Cauchy(1.0, -1.2, 0.3, wavelength_range_nm=(1200.0, 2000.0)).nk(1500.0).real > 0
    assert abs(Cauchy(1.5, 0.004).nk(500.0).real - 1.516) < 1e-12


@pytest.mark.parametrize("call, error, match", [
    # None read as NaN ("got nan"); "500" and True were taken as numbers
    (lambda: Stack.paper().reflectance(None, 0.0), TypeError, r"^wavelength_nm must be a number .*got None$"),
    (lambda: Stack.paper().reflectance("500", 0.0), TypeError, r"^wavelength_nm must be a number .*got '500'$"),
    (lambda: Stack.paper().reflectance(True, 0.0), TypeError, r"^wavelength_nm must be a number .*got True$"),
    (lambda: Stack.paper().reflectance(500.0, True), TypeError, r"^angle_deg must be a number .*got True$"),
    (lambda: Stack(None), TypeError, r"^layers must be a sequence of Layer .*got None$"),   # 'NoneType' not iterable
    (lambda: Stack.paper().reflectance([500.0] * 1000 + ["600"], 0.0), TypeError, r"^wavelength_nm must be a number"),
])
def test_what_is_not_a_number_is_refused_by_name(call, error, match):
    with pytest.raises(error, match=match):
        call()
    assert Stack.paper().reflectance(np.array([500, 600]), 15) == pytest.approx(
        Stack.paper().reflectance([500.0, 600.0], 15.0))


def test_an_absorbing_incident_medium_is_not_dropped_on_the_way_to_a_plugin():
    """to_plugin_properties gave ext_ior 1.0 for a 1 + 0.2i incident medium: another stack."""
    with pytest.raises(ValueError, match=r"incident medium 1\+0.2i absorbs \(k = 0.2\): the plugins' ext_ior"):
        Stack([(1.56, 90.0)], (1.0, 0.2), 1.5).to_plugin_properties()
    assert Stack([(1.56, 90.0)], 1.0, 1.5).to_plugin_properties()["ext_ior"] == 1.0


def test_a_material_named_like_a_built_in_reaches_the_plugins_as_itself(tmp_path):
    """to_plugin_properties wrote a layer's material by name wherever the name was a built-in's:
    a user's chitin.csv (named after its file) reached the plugins as the built-in chitin (probe
    read 0.463 +- 0.004 for the stack's 0.711), Cauchy(1.9, name="bk7") as Schott BK7. Only the
    built-in material itself goes by name now; the rest go as the stack's JSON."""
    from calidea_mi.optics import Cauchy, Layer, Tabulated
    (tmp_path / "chitin.csv").write_text("wavelength_nm,n,k\n300,1.70,0.01\n900,1.65,0.0\n")
    own = Tabulated.from_csv(tmp_path / "chitin.csv")
    wl = np.array([450.0, 550.0, 650.0])
    for stack in (Stack([Layer(own, 90.0), Layer(1.40, 90.0)] * 6, 1.0, 1.56),
                  Stack([Layer(Cauchy(1.9, name="bk7"), 100.0)], 1.0, 1.5)):
        back = Stack.from_plugin_properties(stack.to_plugin_properties())
        np.testing.assert_allclose(back.reflectance(wl, 15.0), stack.reflectance(wl, 15.0), rtol=1e-12)
    builtin = Stack([Layer("chitin_leertouwer", 90.0)], 1.0, 1.5).to_plugin_properties()
    assert builtin["layer_0_material"] == "chitin_leertouwer"     # (still inline: mi.traverse exposes it)
    from calidea_mi.optics.materials import register_material   # (registered after a stack was saved too)
    resin = Cauchy(1.6, 0.01, name="test_resin_named_late")
    register_material(resin)
    assert Stack([Layer("test_resin_named_late", 90.0)], 1.0, 1.5).to_plugin_properties()["layer_0_material"] == \
        "test_resin_named_late"


def test_a_tabulated_material_saves_as_its_table(tmp_path, monkeypatch):
    """A stack read with a CSV material relative to its JSON saved the CSV's path relative to
    the working folder, which the saved JSON's folder then prefixed again (no such CSV file
    'sub/sub/mat.csv'); a table read in um saved no unit and came back as nm (0.4-0.8 nm). The
    JSON now holds the table itself, in nm; an inline table's wavelength_unit is applied."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mat.csv").write_text("400,1.5,0\n800,1.6,0.01\n")
    (tmp_path / "sub" / "stack.json").write_text(
        '{"layers":[{"material":{"type":"tabulated","csv":"mat.csv"},"thickness_nm":100}]}')
    stack = Stack.load("sub/stack.json")
    stack.save("sub/copy.json")
    np.testing.assert_allclose(Stack.load("sub/copy.json").reflectance(500.0, 10.0), stack.reflectance(500.0, 10.0))
    from calidea_mi.optics import Layer, Tabulated, as_material
    (tmp_path / "um.csv").write_text("0.4,1.5,0\n0.8,1.6,0.01\n")
    um = Stack([Layer(Tabulated.from_csv(tmp_path / "um.csv", wavelength_unit="um"), 100.0)], 1.0, 1.5)
    np.testing.assert_allclose(Stack.from_json(um.to_json()).reflectance(500.0, 0.0), um.reflectance(500.0, 0.0))
    inline = as_material({"type": "tabulated", "wavelength_nm": [0.4, 0.8], "n": [1.5, 1.6], "k": [0, 0],
                          "wavelength_unit": "um"})
    assert inline.wavelength_range_nm == (400.0, 800.0)
