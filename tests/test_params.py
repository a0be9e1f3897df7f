import math

import pytest

import taichi_heaplets as th


def test_defaults_are_the_papers():
    m = th.ModelParams(tapping_intensity=16.8)
    assert (m.hop_scale, m.screening, m.angle_of_repose, m.avalanche_rate) == (0.2207, 5.0, math.pi / 6, 1.0)
    assert m.peak_rule == "nearest" and m.intensity_reading == "figures"
    assert m.beta == pytest.approx(3.0) and m.critical_slope == pytest.approx(1 / math.sqrt(3))


def test_frozen():
    m = th.ModelParams(tapping_intensity=1.0)
    with pytest.raises(AttributeError):
        m.hop_scale = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("kwargs, message", [
    (dict(tapping_intensity=float("nan")), "tapping_intensity (A) must be finite, got nan"),
    (dict(tapping_intensity=-1.0), "tapping_intensity (A) = -1.0 is out of range; allowed: [0, inf)"),
    (dict(tapping_intensity=1, hop_scale=-0.1), "hop_scale (xi) = -0.1 is out of range; allowed: [0, inf)"),
    (dict(tapping_intensity=1, screening=-5), "screening (p) = -5 is out of range; allowed: [0, inf)"),
    (dict(tapping_intensity=1, avalanche_rate=0), "avalanche_rate (eta) = 0 is out of range; allowed: (0, inf)"),
    (dict(tapping_intensity=1, angle_of_repose=0.0), "angle_of_repose (theta_c) = 0.0 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    (dict(tapping_intensity=1, angle_of_repose=2.0), "angle_of_repose (theta_c) = 2.0 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    (dict(tapping_intensity=1, peak_rule="highest"), "peak_rule = 'highest' is not allowed; choose one of 'nearest', 'window', 'ascent', 'none'"),
    (dict(tapping_intensity=1, intensity_reading="paper"), "intensity_reading = 'paper' is not allowed; choose one of 'figures', 'printed'"),
    (dict(tapping_intensity=1, peak_radius=0), "peak_radius = 0 is out of range; allowed: integers in [1, 1024]"),
    (dict(tapping_intensity="strong"), "tapping_intensity (A) must be a real number, got 'strong'"),
    (dict(tapping_intensity="12"), "tapping_intensity (A) must be a real number, got '12'"),  # as a scene refuses it
])
def test_model_errors_name_parameter_value_and_range(kwargs, message):
    with pytest.raises(ValueError) as e:
        th.ModelParams(**kwargs)
    assert str(e.value) == message


@pytest.mark.parametrize("kwargs, message", [
    (dict(dt_safety=0), "dt_safety = 0 is out of range; allowed: (0, 3]"),
    (dict(dt_safety=3.5), "dt_safety = 3.5 is out of range; allowed: (0, 3]"),
    (dict(slope_tolerance=0), "slope_tolerance = 0 is out of range; allowed: (0, 1e+12]"),
    (dict(slope_tolerance=-1e-3), "slope_tolerance = -0.001 is out of range; allowed: (0, 1e+12]"),
    (dict(check_interval=0), "check_interval = 0 is out of range; allowed: integers in [1, 256]"),
    (dict(check_interval=2.5), "check_interval must be an integer, got 2.5"),
    (dict(max_iterations=0), "max_iterations = 0 is out of range; allowed: integers in [1, inf)"),
    (dict(dt_safety="1"), "dt_safety must be a real number, got '1'"),
    (dict(scheme="rkl2", dt_safety=2.5), "dt_safety = 2.5 is out of range for scheme = 'rkl2'; allowed: (0, 2] "
                                          "(above it its super steps can cycle without meeting the stop rule; "
                                          "explicit and rkl1 take up to 3)"),
])
def test_solver_errors(kwargs, message):
    with pytest.raises(ValueError) as e:
        th.SolverParams(**kwargs)
    assert str(e.value) == message


def test_rkl2_takes_dt_safety_up_to_2_and_the_accuracy_grid_leaves_out_the_rest():
    from taichi_heaplets.accuracy import DT_SAFETY, grid
    assert th.SolverParams(scheme="rkl2", dt_safety=2.0).dt_safety == 2.0
    assert th.SolverParams(scheme="rkl1", dt_safety=3.0).dt_safety == th.SolverParams(dt_safety=3.0).dt_safety == 3.0
    settings = grid(schemes=("explicit", "rkl2", "rkl1"), precisions=("f32",))
    taken = {(s.solver.scheme, s.solver.dt_safety) for s in settings}
    assert max(DT_SAFETY) == 3.0 and ("explicit", 3.0) in taken and ("rkl1", 3.0) in taken
    assert {c for scheme, c in taken if scheme == "rkl2"} == {c for c in DT_SAFETY if c <= 2.0}


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown key 'tapping' in model; allowed: "):
        th.ModelParams.from_dict({"tapping": 3}, where="model")
    m = th.ModelParams.from_dict({"tapping_intensity": 3})
    assert th.ModelParams.from_dict(m.to_dict()) == m
