"""The state filter's self-checks name a wrong vehicle file (issue 15: 10 % errors in mass and wheel radius
are detected) and stay silent on the right one."""
import pytest

from services.common.params import load_vehicle
from vdse import evaluation as ev
from vdse.estimator import Estimator


@pytest.fixture(scope="module")
def log():
    return ev.simulate_cached("clothoid_split_mu", seed=0, rate_hz=100.0)


def _checks(log, tmp_path, **scale):
    p = load_vehicle().vehicle
    f = tmp_path / "v.toml"
    f.write_text("[vehicle]\n" + "".join(f"{k} = {getattr(p, k) * v!r}\n" for k, v in scale.items()))
    e = Estimator(vehicle_file=f if scale else None)
    e.replay(log)
    return e.self_checks()


def test_the_right_vehicle_file_gives_no_message(log, tmp_path):
    s = _checks(log, tmp_path)
    assert s["messages"] == []
    assert s["mass"]["ratio"] == pytest.approx(1.0, abs=0.03)
    assert s["yaw_gain"]["ratio"] == pytest.approx(1.0, abs=0.03)


@pytest.mark.parametrize("scale", [1.1, 0.9])
def test_a_10_percent_mass_error_is_named(log, tmp_path, scale):
    s = _checks(log, tmp_path, mass=scale)
    assert any(m.startswith("mass looks") for m in s["messages"]), s
    assert s["mass"]["ratio"] == pytest.approx(1.0 / scale, abs=0.04)


@pytest.mark.parametrize("scale", [1.1, 0.9])
def test_a_10_percent_wheel_radius_error_is_named(log, tmp_path, scale):
    s = _checks(log, tmp_path, wheel_radius=scale)
    assert any(m.startswith("wheel radius looks") for m in s["messages"]), s
    word = "smaller" if scale > 1 else "larger"
    assert any(word in m for m in s["messages"] if m.startswith("wheel radius"))
