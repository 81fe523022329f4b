"""The built-in models and the model contract: loading, parameters, linearization, model files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt import InputError, ModelError, load_model

#: A, B, Bw are CasADi Jacobians of polynomial/rational expressions: equal to the closed forms up
#: to a few roundings.
JACOBIAN_RTOL = 1e-12
#: Two float evaluations of one closed-form expression.
CLOSED_FORM_RTOL = 1e-12
#: A certificate's figure against its exact value (it is inflated by ~1e-9 rounding margins).
CERT_RTOL = 1e-6

SPEEDS = [5.0, 12.5, 30.0, 60.0]  # m/s; the paper's design speed is 30 m/s (sec. 5.2)

# The vehicle's parameters (paper sec. 5.2, quoting Zhang, 2007) and a second, different vehicle.
PAPER_VEHICLE = {
    "m": 1500.0,
    "Iz": 6000.0,
    "a": 1.1,
    "b": 1.4,
    "kf": 64000.0,
    "kr": 52000.0,
    "lw": 0.2,
}
OTHER_VEHICLE = {
    "m": 1200.0,
    "Iz": 2500.0,
    "a": 1.0,
    "b": 1.6,
    "kf": 80000.0,
    "kr": 90000.0,
    "lw": -0.1,
}


def fws_closed_form(m, Iz, a, b, kf, kr, lw, v):
    """A, B of eq. (24) and Bw of eq. (26), typed from the paper (sec. 5.2)."""
    A = np.array(
        [
            [-(kf + kr) / (m * v), (b * kr - a * kf) / (m * v**2) - 1.0],
            [(b * kr - a * kf) / Iz, -(a**2 * kf + b**2 * kr) / (Iz * v)],
        ]
    )
    B = np.array([[kf / (m * v), kr / (m * v)], [a * kf / Iz, -b * kr / Iz]])
    Bw = np.array([[1.0], [m * v * lw / Iz]])
    return A, B, Bw


def test_builtin_models_are_listed():
    assert {"scalar_input", "four_wheel_steering"} <= set(qfi_opt.builtin_models())


def test_scalar_example_matrices(scalar_plant):
    # paper eq. (20): x' = x + 4 u + w
    np.testing.assert_array_equal(scalar_plant.A, [[1.0]])
    np.testing.assert_array_equal(scalar_plant.B, [[4.0]])
    np.testing.assert_array_equal(scalar_plant.Bw, [[1.0]])


def test_scalar_model_weights():
    model = load_model("scalar_input")
    # paper sec. 5.1: Q = R = 1, L = 0.25
    np.testing.assert_array_equal(model.weights["Q"], [[1.0]])
    np.testing.assert_array_equal(model.weights["R"], [[1.0]])
    np.testing.assert_array_equal(model.weights["L"], [[0.25]])


def test_fws_defaults_are_the_papers_vehicle():
    model = load_model("four_wheel_steering")
    for name, value in PAPER_VEHICLE.items():  # paper sec. 5.2
        assert model.parameters[name] == value
    assert model.parameters["v"] == 30.0  # paper sec. 5.2: v = 30 m/s
    # paper sec. 5.2: rho = 1.2258 kg/m^3, C_F = 0.7, A_c = 0.001 m^2
    assert (model.parameters["rho"], model.parameters["CF"], model.parameters["Ac"]) == (
        1.2258,
        0.7,
        0.001,
    )
    # paper sec. 5.2: Q = I_2, R = 2 I_2
    np.testing.assert_array_equal(model.weights["Q"], np.eye(2))
    np.testing.assert_array_equal(model.weights["R"], 2.0 * np.eye(2))


def test_every_builtin_parameter_has_unit_and_source():
    for name in qfi_opt.builtin_models():
        for info in load_model(name).parameter_info:
            assert info.unit and info.source and info.doc, (name, info)


@pytest.mark.parametrize("v", SPEEDS)
@pytest.mark.parametrize("vehicle", [PAPER_VEHICLE, OTHER_VEHICLE], ids=["paper", "other"])
def test_fws_matches_closed_form(vehicle, v):
    plant = load_model("four_wheel_steering", **vehicle).linearize(v=v)
    A, B, Bw = fws_closed_form(**vehicle, v=v)
    np.testing.assert_allclose(plant.A, A, rtol=JACOBIAN_RTOL, atol=0)
    np.testing.assert_allclose(plant.B, B, rtol=JACOBIAN_RTOL, atol=0)
    np.testing.assert_allclose(plant.Bw, Bw, rtol=JACOBIAN_RTOL, atol=0)
    assert plant.parameters["v"] == v


def test_fws_paper_bw_at_30():
    plant = load_model("four_wheel_steering").linearize()
    # paper eq. (26): Bw = [1, m v lw / Iz]' = [1, 1500 * 30 * 0.2 / 6000]' = [1, 1.5]'
    np.testing.assert_allclose(plant.Bw, [[1.0], [1.5]], rtol=JACOBIAN_RTOL)


def test_fws_crosswind_helper():
    model = load_model("four_wheel_steering")
    params = model.module.Parameters()
    # paper sec. 5.2: F_w = 1/2 rho C_F A_c v_w^2, w = F_w / (m v); v_w = 10 m/s
    expected = 0.5 * 1.2258 * 0.7 * 0.001 * 10.0**2 / (1500.0 * 30.0)
    assert math.isclose(model.module.crosswind(10.0, params), expected, rel_tol=CLOSED_FORM_RTOL)


def test_linearize_many_equals_linearize_pointwise():
    model = load_model("four_wheel_steering", **OTHER_VEHICLE)
    v = np.array([5.0, 7.5, 12.5, 30.0, 45.0, 60.0])
    mass = np.linspace(900.0, 2100.0, v.size)
    A, B, Bw = model.linearize_many(v=v, m=mass, lw=0.3)  # lw broadcast to every point
    assert A.shape == (v.size, 2, 2) and B.shape == (v.size, 2, 2) and Bw.shape == (v.size, 2, 1)
    for k in range(v.size):
        one = model.linearize(v=v[k], m=mass[k], lw=0.3)
        np.testing.assert_allclose(A[k], one.A, rtol=JACOBIAN_RTOL, atol=0)
        np.testing.assert_allclose(B[k], one.B, rtol=JACOBIAN_RTOL, atol=0)
        np.testing.assert_allclose(Bw[k], one.Bw, rtol=JACOBIAN_RTOL, atol=0)
        closed = fws_closed_form(**{**OTHER_VEHICLE, "m": mass[k], "lw": 0.3}, v=v[k])
        np.testing.assert_allclose(A[k], closed[0], rtol=JACOBIAN_RTOL, atol=0)


def test_linearize_many_single_point():
    model = load_model("four_wheel_steering")
    A, _, _ = model.linearize_many(v=[12.5])
    np.testing.assert_allclose(A[0], model.linearize(v=12.5).A, rtol=JACOBIAN_RTOL, atol=0)


def test_with_values_and_overrides():
    model = load_model("four_wheel_steering", v=12.5)
    assert model.parameters["v"] == 12.5
    assert model.defaults["v"] == 30.0
    assert model.with_values(v=60.0).parameters["v"] == 60.0
    assert model.parameters["v"] == 12.5  # frozen: with_values returns a new plant


# --- bad input -----------------------------------------------------------------------------


def test_unknown_model():
    with pytest.raises(ModelError, match=r"unknown model 'no_such_model'.*four_wheel_steering"):
        load_model("no_such_model")


def test_unknown_parameter():
    with pytest.raises(InputError, match=r"has no parameter 'foo'.*v"):
        load_model("four_wheel_steering", foo=1.0)
    with pytest.raises(InputError, match=r"has no parameter 'foo'"):
        load_model("four_wheel_steering").linearize(foo=1.0)
    with pytest.raises(InputError, match=r"has no parameter 'foo'"):
        load_model("four_wheel_steering").linearize_many(foo=[1.0, 2.0])


@pytest.mark.parametrize("v", [0.0, -5.0])
def test_nonpositive_speed(v):
    with pytest.raises(InputError, match=rf"parameter v = {v:g} m/s .* must be > 0"):
        load_model("four_wheel_steering", v=v)
    with pytest.raises(InputError, match=r"parameter v = .* must be > 0"):
        load_model("four_wheel_steering").linearize(v=v)
    with pytest.raises(InputError, match=r"parameter v = .* must be > 0"):
        load_model("four_wheel_steering").linearize_many(v=[10.0, v, 20.0])


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_parameter(value):
    with pytest.raises(InputError, match=r"parameter v = .* is not finite"):
        load_model("four_wheel_steering", v=value)
    with pytest.raises(InputError, match=r"not finite"):
        load_model("four_wheel_steering").linearize_many(v=[10.0, value])


def test_non_numeric_parameter():
    with pytest.raises(InputError, match=r"parameter v must be a number; got 'fast'"):
        load_model("four_wheel_steering", v="fast")


def test_linearize_many_bad_grids():
    model = load_model("four_wheel_steering")
    with pytest.raises(InputError, match=r"different lengths"):
        model.linearize_many(v=[10.0, 20.0], m=[1000.0, 1100.0, 1200.0])
    with pytest.raises(InputError, match=r"must be 1-D"):
        model.linearize_many(v=[[10.0, 20.0]])


# --- user model files ----------------------------------------------------------------------


def test_user_model_file_works_like_a_builtin(user_model_file):
    model = load_model(user_model_file)
    assert model.name == "user_scalar"
    plant = model.linearize()
    # the file's f: x' = 2 x + 3 u + 1.5 w
    np.testing.assert_array_equal(plant.A, [[2.0]])
    np.testing.assert_array_equal(plant.B, [[3.0]])
    np.testing.assert_array_equal(plant.Bw, [[1.5]])
    plant = load_model(str(user_model_file), a=-1.0).linearize(b=5.0)
    np.testing.assert_array_equal(plant.A, [[-1.0]])
    np.testing.assert_array_equal(plant.B, [[5.0]])
    with pytest.raises(InputError, match=r"parameter b = 0 .* must be > 0"):
        load_model(user_model_file, b=0.0)
    with pytest.raises(InputError, match=r"has no parameter 'v'"):
        load_model(user_model_file, v=1.0)
    d = qfi_opt.design(load_model(user_model_file).linearize())
    # LQR of x' = 2x + 3u, Q = R = 1: 4P - 9P^2 + 1 = 0, P = (2 + sqrt(13)) / 9, K = -3 P
    assert math.isclose(d.K[0, 0], -3.0 * (2.0 + math.sqrt(13.0)) / 9.0, rel_tol=CLOSED_FORM_RTOL)
    np.testing.assert_allclose(
        d.Kw, [[-0.5]], rtol=CLOSED_FORM_RTOL
    )  # B Kw + Bw = 0: Kw = -1.5 / 3
    np.testing.assert_array_equal(d.L, [[0.5]])  # the file's WEIGHTS["L"]
    c = qfi_opt.certify(d, alpha=1.0)
    # -L Bw = -0.75: M = 1, beta = -0.75, error bound = 1 * 1 / 0.75
    assert c.verified and math.isclose(c.error_bound, 1.0 / 0.75, rel_tol=CERT_RTOL)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_model_file_missing(tmp_path):
    with pytest.raises(InputError, match=r"model file .*nope\.py does not exist"):
        load_model(tmp_path / "nope.py")


def test_model_file_wrong_suffix(tmp_path):
    path = _write(tmp_path / "plant.txt", "A = 1")
    with pytest.raises(InputError, match=r"must end in \.py, \.json or \.toml"):
        load_model(path)


def test_model_file_that_fails_to_import(tmp_path):
    path = _write(tmp_path / "broken.py", "raise RuntimeError('boom')\n")
    with pytest.raises(ModelError, match=r"failed to import: RuntimeError: boom"):
        load_model(path)


def test_model_file_without_f(tmp_path, user_model_file):
    text = user_model_file.read_text().replace("def f(", "def g(")
    with pytest.raises(ModelError, match=r"does not define f"):
        load_model(_write(tmp_path / "no_f.py", text))


def test_model_file_not_at_equilibrium(tmp_path, user_model_file):
    text = user_model_file.read_text().replace("+ p.bw * w[0]", "+ p.bw * w[0] + 1.0")
    with pytest.raises(ModelError, match=r"origin is not an equilibrium"):
        load_model(_write(tmp_path / "offset.py", text)).linearize()


def test_model_file_wrong_output_size(tmp_path, user_model_file):
    text = user_model_file.read_text().replace(
        "return p.a * x[0] + p.b * u[0] + p.bw * w[0]",
        "return [p.a * x[0], p.b * u[0] + p.bw * w[0]]",
    )
    with pytest.raises(ModelError, match=r"returns shape \(2, 1\); expected \(1, 1\)"):
        load_model(_write(tmp_path / "two_rows.py", text))


def test_model_file_may_return_a_list(tmp_path, user_model_file):
    text = user_model_file.read_text().replace(
        "return p.a * x[0] + p.b * u[0] + p.bw * w[0]",
        "return [p.a * x[0] + p.b * u[0] + p.bw * w[0]]",
    )
    plant = load_model(_write(tmp_path / "as_list.py", text)).linearize()
    np.testing.assert_array_equal(plant.A, [[2.0]])  # the file's f: x' = 2 x + 3 u + 1.5 w


def test_model_file_bad_weights(tmp_path, user_model_file):
    text = user_model_file.read_text().replace('"L": [[0.5]]', '"S": [[0.5]]')
    with pytest.raises(ModelError, match=r"unknown key 'S'"):
        load_model(_write(tmp_path / "bad_weights.py", text))
    text = user_model_file.read_text().replace('"L": [[0.5]]', '"L": [[0.5, 1.0]]')
    with pytest.raises(InputError, match=r"L of model .* has shape \(1, 2\); expected \(1, 1\)"):
        load_model(_write(tmp_path / "bad_l.py", text))


# --- plant files ---------------------------------------------------------------------------

SCALAR_PLANT = {"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]], "Q": [[1.0]], "R": [[1.0]]}


def test_json_plant_file(tmp_path):
    path = _write(tmp_path / "scalar.json", json.dumps(SCALAR_PLANT))
    model = load_model(path)
    plant = model.linearize()
    np.testing.assert_array_equal(plant.A, [[1.0]])
    np.testing.assert_array_equal(plant.B, [[4.0]])
    np.testing.assert_array_equal(model.weights["R"], [[1.0]])
    assert model.parameters == {}
    # paper sec. 5.1: K = -1.2808 for Q = R = 1
    assert round(qfi_opt.design(plant).K[0, 0], 4) == -1.2808


def test_toml_plant_file(tmp_path):
    text = 'name = "vehicle"\nA = [[-1.0, 2.0], [0.0, -3.0]]\nB = [[1.0], [1.0]]\n'
    text += "Bw = [[2.0], [2.0]]\nQ = [[1.0, 0.0], [0.0, 1.0]]\nR = [[1.0]]\n"
    model = load_model(_write(tmp_path / "vehicle.toml", text))
    assert model.name == "vehicle"
    plant = model.linearize()
    np.testing.assert_array_equal(plant.A, [[-1.0, 2.0], [0.0, -3.0]])
    np.testing.assert_array_equal(plant.Bw, [[2.0], [2.0]])


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("{not json", r"is not valid JSON"),
        ("[1, 2, 3]", r"must hold an object with keys A, B, Bw"),
        ('{"A": [[1.0]], "B": [[4.0]]}', r"lacks Bw"),
        ('{"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]], "C": [[1.0]]}', r"unknown keys \['C'\]"),
        ('{"A": [[NaN]], "B": [[4.0]], "Bw": [[1.0]]}', r"A has a non-finite entry nan"),
        ('{"A": [[1.0]], "B": [[Infinity]], "Bw": [[1.0]]}', r"B has a non-finite entry inf"),
        ('{"A": [[1.0, 0.0]], "B": [[4.0]], "Bw": [[1.0]]}', r"A must be square"),
        (
            '{"A": [[1.0]], "B": [[4.0], [1.0]], "Bw": [[1.0]]}',
            r"B has shape \(2, 1\); expected \(1",
        ),
        ('{"A": [[1.0]], "B": [[4.0]], "Bw": [["x"]]}', r"Bw must be a matrix of numbers"),
    ],
)
def test_bad_json_plant_file(tmp_path, text, pattern):
    with pytest.raises(InputError, match=pattern):
        load_model(_write(tmp_path / "plant.json", text))


def test_plant_file_not_utf8(tmp_path):
    path = tmp_path / "plant.json"
    path.write_bytes(b'{"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]], "name": "\xff\xfe"}')
    with pytest.raises(InputError, match=r"is not valid JSON"):
        load_model(path)


def test_plant_file_is_a_directory(tmp_path):
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(InputError, match=r"does not exist \(or is not a file\)"):
        load_model(tmp_path / "dir.json")


def test_bad_toml_plant_file(tmp_path):
    with pytest.raises(InputError, match=r"is not valid TOML"):
        load_model(_write(tmp_path / "plant.toml", "A = [[1.0]\n"))
