"""Literature materials (calidea_mi.optics.library) against published values, and the
refractiveindex.info YAML reader on small files written here."""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from calidea_mi.optics import Layer, Stack, as_material, material, read_refractiveindex_yaml
from calidea_mi.optics.library import LIBRARY, CauchyExponential, RefractiveIndexFormula

# Fraunhofer lines [nm]
F_LINE, D_LINE, C_LINE = 486.13, 589.29, 656.27


# ---------------------------------------------------------------- published values
def test_chitin_matches_leertouwer_measurements():
    """Opt. Express 19, 24061 (2011): n = 1.572, 1.552, 1.541 at 400, 500, 600 nm (their data,
    not the fit), and n(550) within 0.005 of their Cauchy A + B / l^2."""
    chitin = material("chitin_leertouwer")
    n = chitin.nk([400.0, 500.0, 600.0]).real
    np.testing.assert_allclose(n, [1.572, 1.552, 1.541], atol=1.5e-3)
    assert abs(chitin.nk(550.0).real - (1.517 + 8.80e3 / 550.0 ** 2)) < 0.005
    assert np.all(chitin.nk(np.linspace(360, 830, 48)).imag == 0)


def test_melanin_absorption_decreases_with_wavelength():
    mel = material("melanin_stavenga")
    wl = np.linspace(360, 830, 95)
    nk = mel.nk(wl)
    assert np.all(np.diff(nk.imag) < 0) and np.all(nk.imag > 0)
    assert np.all(np.diff(nk.real) < 0)            # normal dispersion
    assert nk.imag[0] / nk.imag[-1] == pytest.approx(np.exp((830 - 360) / 270.0), rel=1e-9)
    assert mel.nk(500.0) == pytest.approx(1.648 + 2.37e4 / 500 ** 2 + 0.56j * np.exp(-500 / 270))


def test_water_daimon_sodium_line_and_abbe_number():
    """n_D = 1.3330 (water at 20 C: 1.33299 in handbooks; Daimon's fit gives 1.33335) and the
    Abbe number V_d = (n_D - 1) / (n_F - n_C) ~ 55.7."""
    w = material("water_daimon")
    nF, nD, nC = w.nk([F_LINE, D_LINE, C_LINE]).real
    assert nD == pytest.approx(1.3330, abs=5e-4)
    assert (nD - 1) / (nF - nC) == pytest.approx(55.7, abs=0.5)


def test_glasses_reused_from_materials():
    assert LIBRARY["bk7"] is material("bk7") and LIBRARY["fused_silica"] is material("fused_silica")
    bk7 = LIBRARY["bk7"]
    assert bk7.nk(587.56).real == pytest.approx(1.5168, abs=1e-4)
    nF, nD, nC = bk7.nk([F_LINE, 587.56, C_LINE]).real
    assert (nD - 1) / (nF - nC) == pytest.approx(64.17, abs=0.05)  # Schott catalogue V_d
    assert LIBRARY["fused_silica"].nk(589.3).real == pytest.approx(1.4585, abs=1e-4)


def test_silver_mirror_reflects_over_90_percent():
    wl = np.linspace(450, 800, 71)
    R = Stack([], 1.0, "silver_jc").reflectance(wl, 0.0)
    assert np.all(R > 0.9)
    # an independent closed form from the table's n, k (normal incidence Fresnel)
    nk = material("silver_jc").nk(wl)
    np.testing.assert_allclose(R, np.abs((1 - nk) / (1 + nk)) ** 2, rtol=1e-10)


def test_gold_reflectance_edge_between_500_and_550_nm():
    wl = np.linspace(440, 700, 261)
    R = Stack([], 1.0, "gold_jc").reflectance(wl, 0.0)
    assert np.all(R[wl <= 490] < 0.5) and np.all(R[wl >= 620] > 0.9)
    edge = wl[np.argmax(np.gradient(R, wl))]
    assert 500 <= edge <= 550


def test_metal_tables_cover_what_they_say_and_refuse_outside():
    for name in ("silver_jc", "gold_jc"):
        lo, hi = material(name).wavelength_range_nm
        assert lo == pytest.approx(367.91, abs=0.01) and hi == pytest.approx(821.09, abs=0.01)
        with pytest.raises(ValueError, match=name):
            material(name).nk(850.0)


@pytest.mark.parametrize("name", ["chitin_leertouwer", "melanin_stavenga", "water_daimon", "gold_jc"])
def test_numpy_and_drjit_backends_agree(name):
    st = Stack([Layer(name, 120.0), Layer(1.40, 90.0)], 1.0, 1.56)
    wl = np.linspace(400, 800, 41)[:, None]
    ang = np.array([0.0, 30.0, 60.0])
    a = st.reflectance(wl, ang)
    b = st.reflectance(wl, ang, backend="drjit", precision="double")
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_stacks_of_library_materials_survive_json():
    st = Stack([Layer("melanin_stavenga", 80), Layer(CauchyExponential(1.6, 1e4, 0.1, 300.0, name="pig"), 60),
                Layer("gold_jc", 20)], 1.0, 1.56)
    back = Stack.from_dict(json.loads(json.dumps(st.to_dict())))
    wl = np.linspace(400, 800, 21)
    np.testing.assert_allclose(back.reflectance(wl, 20.0), st.reflectance(wl, 20.0), rtol=1e-12)


def test_library_names_cannot_be_taken_twice():
    from calidea_mi.optics.materials import ConstantIndex, register_material
    with pytest.raises(ValueError, match="already a built-in"):
        register_material(ConstantIndex(1.33, name="water_daimon"))


def test_plugin_accepts_library_layers_and_refuses_short_tables():
    import mitsuba as mi
    import calidea_mi  # noqa: F401  registers the plugins
    mi.set_variant("scalar_spectral")
    bsdf = {"type": "multilayer", "layer_0_material": "melanin_stavenga", "layer_0_thickness_nm": 50.0,
            "method": "exact"}
    mi.load_dict(bsdf)
    bsdf["layer_0_material"] = "silver_jc"  # 368-821 nm: Mitsuba samples 360-830 nm
    with pytest.raises(Exception, match="outside the range of material 'silver_jc'"):
        mi.load_dict(bsdf)


# ---------------------------------------------------------------- refractiveindex.info YAML
BK7_FORMULA2 = """\
    REFERENCES: "SCHOTT Zemax catalog 2017-01-20b (N-BK7)"
    DATA:
      - type: formula 2
        wavelength_range: 0.3 2.5
        coefficients: 0 1.03961212 0.00600069867 0.231792344 0.0200179144 1.01046945 103.560653
    """


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_yaml_bk7_formula2_equals_the_builtin(tmp_path):
    m = read_refractiveindex_yaml(_write(tmp_path, "N-BK7.yml", BK7_FORMULA2))
    assert isinstance(m, RefractiveIndexFormula) and m.name == "N-BK7"
    wl = np.linspace(300, 2500, 50)
    np.testing.assert_allclose(m.nk(wl), material("bk7").nk(wl), rtol=1e-13)
    assert m.nk(587.56).real == pytest.approx(1.5168, abs=1e-4)
    for bad in (299.0, 2501.0):
        with pytest.raises(ValueError, match="outside the range"):
            m.nk(bad)


def test_yaml_formula1_malitson_and_formula6_ciddor_air(tmp_path):
    silica = read_refractiveindex_yaml(_write(tmp_path, "silica.yml", """\
        DATA:
          - type: formula 1
            wavelength_range: 0.21 3.71
            coefficients: 0 0.6961663 0.0684043 0.4079426 0.1162414 0.8974794 9.896161
        """))
    assert silica.nk(589.3).real == pytest.approx(1.4585, abs=1e-4)
    air = read_refractiveindex_yaml(_write(tmp_path, "air.yml", """\
        DATA:
          - type: formula 6
            wavelength_range: 0.23 1.690
            coefficients: 0 0.05792105 238.0185 0.00167917 57.362
        """))
    assert air.nk(589.3).real - 1 == pytest.approx(2.77e-4, abs=3e-6)  # standard air (Ciddor 1996)


def test_yaml_formula4_reduces_to_formula2_and_cauchy_formula5(tmp_path):
    """Formula 4 with exponents 2 and C4^C5 = C is the same Sellmeier as formula 2."""
    f2 = read_refractiveindex_yaml(_write(tmp_path, "f2.yml", BK7_FORMULA2))
    B1, C1, B2, C2 = 1.03961212, 0.00600069867, 0.231792344, 0.0200179144
    f2_two = RefractiveIndexFormula(2, (0, B1, C1, B2, C2), (300.0, 2500.0))
    f4 = RefractiveIndexFormula(4, (1, B1, 2, C1, 1, B2, 2, C2, 1), (300.0, 2500.0))
    wl = np.linspace(300, 2500, 30)
    np.testing.assert_allclose(f4.nk(wl), f2_two.nk(wl), rtol=1e-13)
    assert not np.allclose(f4.nk(wl), f2.nk(wl))  # the third term matters (a real difference)
    cauchy = read_refractiveindex_yaml(_write(tmp_path, "chitin.yml", """\
        DATA:
          - type: formula 5
            wavelength_range: 0.36 0.83
            coefficients: 1.517 0.0088 -2
        """))
    np.testing.assert_allclose(cauchy.nk([400, 550, 800]), material("chitin_leertouwer").nk([400, 550, 800]),
                               rtol=1e-13)


def test_yaml_tabulated_nk_interpolates_and_refuses_outside(tmp_path):
    m = read_refractiveindex_yaml(_write(tmp_path, "metal.yml", """\
        REFERENCES: "made up for a test"
        DATA:
          - type: tabulated nk
            data: |
                0.400 1.0 2.0
                0.500 0.5 3.0
                0.600 0.2 4.0
        """))
    assert m.wavelength_range_nm == (400.0, 600.0)
    assert m.nk(450.0) == pytest.approx(0.75 + 2.5j)
    with pytest.raises(ValueError, match="700 nm is outside"):
        m.nk(700.0)


def test_yaml_tabulated_n_and_k_on_different_grids_keep_both_curves(tmp_path):
    m = read_refractiveindex_yaml(_write(tmp_path, "nk.yml", """\
        DATA:
          - type: tabulated n
            data: |
                0.40 1.50
                0.50 1.48
                0.70 1.46
          - type: tabulated k
            data: |
                0.45 0.010
                0.60 0.004
                0.80 0.001
        """))
    assert m.wavelength_range_nm == (450.0, 700.0)
    wl = np.linspace(450, 700, 251)
    nk = m.nk(wl)
    np.testing.assert_allclose(nk.real, np.interp(wl, [400, 500, 700], [1.50, 1.48, 1.46]), atol=1e-14)
    np.testing.assert_allclose(nk.imag, np.interp(wl, [450, 600, 800], [0.010, 0.004, 0.001]), atol=1e-14)


def test_yaml_formula_with_tabulated_k(tmp_path):
    text = BK7_FORMULA2.rstrip(" ") + (
        "      - type: tabulated k\n"
        "        data: |\n"
        "            0.35 1e-6\n"
        "            0.50 1e-8\n"
        "            1.00 1e-9\n")
    m = read_refractiveindex_yaml(_write(tmp_path, "bk7k.yml", text))
    assert m.wavelength_range_nm == (350.0, 1000.0)
    assert m.nk(425.0).imag == pytest.approx(0.5 * (1e-6 + 1e-8))
    assert m.nk(425.0).real == pytest.approx(material("bk7").nk(425.0).real, rel=1e-14)
    st = Stack([Layer(m, 500.0)], 1.0, 1.56)
    back = Stack.from_dict(json.loads(json.dumps(st.to_dict())))
    np.testing.assert_allclose(back.reflectance([400, 600], 10.0), st.reflectance([400, 600], 10.0), rtol=1e-13)
    wl = np.linspace(360, 830, 48)[:, None]
    a = st.reflectance(wl, [0.0, 45.0])
    b = st.reflectance(wl, [0.0, 45.0], backend="drjit", precision="double")
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_yaml_file_from_a_stack_json(tmp_path):
    _write(tmp_path, "N-BK7.yml", BK7_FORMULA2)
    m = as_material({"type": "refractiveindex_yaml", "yaml": "N-BK7.yml"}, base_dir=tmp_path)
    assert m.nk(587.56).real == pytest.approx(1.5168, abs=1e-4)


@pytest.mark.parametrize("text, problem", [
    ("DATA: [unclosed\n", "not a readable YAML file"),
    ("REFERENCES: x\n", "needs a non-empty 'DATA' list"),
    ("DATA:\n  - type: tabulated q\n    data: '0.4 1'\n", "unknown type 'tabulated q'"),
    ("DATA:\n  - type: formula 12\n    wavelength_range: 0.3 1\n    coefficients: 1\n", "formulas are 1..9"),
    ("DATA:\n  - type: formula 2\n    coefficients: 0 1 0.01\n", "missing 'wavelength_range'"),
    ("DATA:\n  - type: formula 2\n    wavelength_range: 0.3 1\n    coefficients: 0 1\n", "come in pairs"),
    ("DATA:\n  - type: formula 2\n    wavelength_range: 0.3 1\n    coefficients: 0 one 2\n", "must be numbers"),
    ("DATA:\n  - type: tabulated nk\n    data: |\n      0.4 1 0\n      0.5 x 0\n", "data line 2 is not numbers"),
    ("DATA:\n  - type: tabulated nk\n    data: |\n      0.4 1 0\n      0.5 1\n", "data line 2 needs 3"),
    ("DATA:\n  - type: tabulated k\n    data: |\n      0.4 0.1\n      0.5 0.1\n", "no real part n"),
    ("DATA:\n  - type: tabulated n\n    data: |\n      0.4 1.5\n      0.5 1.5\n"
     "  - type: tabulated nk\n    data: |\n      0.4 1.5 0\n      0.5 1.5 0\n", "a second n source"),
    ("DATA:\n  - type: tabulated nk\n    data: |\n      0.5 1 0\n      0.4 1 0\n", "strictly increasing"),
    ("DATA:\n  - type: formula 2\n    wavelength_range: 0.3 1\n    coefficients: -2 0 0.01\n", "no real index"),
])
def test_yaml_bad_files_give_one_line_errors_naming_the_file(tmp_path, text, problem):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        read_refractiveindex_yaml(path)
    message = str(info.value)
    assert str(path) in message and problem in message and "\n" not in message


def test_yaml_missing_file(tmp_path):
    with pytest.raises(ValueError, match="no such refractiveindex.info file"):
        read_refractiveindex_yaml(tmp_path / "none.yml")


def test_a_resonance_inside_the_range_is_refused():
    """A weak pole's band of n^2 < 0 is narrower than the 257-point check's steps (1.8 %): a
    Sellmeier term B = 0.001 at 500 nm (C = 0.25 um^2) and the same refractiveindex.info formula
    1 passed, then gave n = nan, inf and R = nan at 499.9 and 500 nm, with no warning. The
    poles are known exactly, and refused inside the range; formula 2 squares nothing."""
    from calidea_mi.optics import Sellmeier
    from calidea_mi.optics.library import RefractiveIndexFormula
    with pytest.raises(ValueError, match=r"sellmeier coefficients have a resonance at 500 nm, inside 200-20000 nm"):
        Sellmeier((0.001,), (0.25,))
    with pytest.raises(ValueError, match=r"formula 1 has a resonance at 500 nm, inside 300-800 nm"):
        RefractiveIndexFormula(1, (0.0, 0.001, 0.5), wavelength_range_nm=(300.0, 800.0))
    with pytest.raises(ValueError, match=r"formula 2 has a resonance at 500 nm"):
        RefractiveIndexFormula(2, (0.0, 0.001, 0.25), wavelength_range_nm=(300.0, 800.0))
    for number, c in ((8, (0.3, 0.0005, 0.25, 0.0)), (9, (2.0, 0.001, 0.25, 0.0, 0.0, 0.0)),
                      (4, (2.0, 0.001, 2.0, -0.5, 2.0))):         # (formula 4: a negative base squared)
        with pytest.raises(ValueError, match=rf"formula {number} has a resonance at 500 nm"):
            RefractiveIndexFormula(number, c, wavelength_range_nm=(300.0, 800.0))
    ok = Sellmeier((0.001,), (0.25,), wavelength_range_nm=(520.0, 800.0))      # (its pole outside the range)
    assert np.isfinite(ok.nk(np.array([520.0, 800.0]))).all()
