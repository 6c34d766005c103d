"""The closed-loop harness: ZOH timing, disturbances, noise, saturation accounting."""

import pytest
import torch

from hcdrnn.control import PAPER_DISTURBANCE, ClosedLoopConfig, Pulse, StepInfo, iae, run_closed_loop
from hcdrnn.errors import ConfigError
from hcdrnn.plant import default_params, inverse_dynamics, simulate
from hcdrnn.plant.trajectories import HOME_POSE, Trajectory, paper_sinusoid, time_grid

torch.set_num_threads(1)
PLANT = default_params()


def hold_home(seconds: float) -> Trajectory:
    t = time_grid(seconds, 0.01)
    pose = torch.tensor(HOME_POSE, dtype=torch.float64).repeat(len(t), 1)
    return Trajectory(t, pose, torch.zeros_like(pose), torch.zeros_like(pose), "home")


class Replay:
    """Plays back a fixed force sequence (open loop) and records what it was shown."""

    horizon = 2

    def __init__(self, forces):
        self.forces, self.seen = forces, []

    def reset(self, batch=1):
        self.k = 0

    def step(self, measurement, reference):
        self.seen.append((measurement, reference))
        f = self.forces[:, self.k]
        self.k += 1
        return f, StepInfo(iterations=1)


def test_open_loop_replay_equals_plant_simulation():
    ref = hold_home(0.2)
    zero = torch.zeros(1, 6, dtype=torch.float64)
    static = inverse_dynamics(ref.pose[:1], zero, zero, PLANT)
    forces = static[:, None].repeat(1, len(ref), 1) + 0.3 * torch.sin(torch.arange(len(ref)))[None, :, None]
    result = run_closed_loop(PLANT, Replay(forces), ref)
    trace = simulate(ref.pose[:1], zero, forces[:, :-1], 0.01, PLANT)
    torch.testing.assert_close(result.pose, trace.pose, rtol=0, atol=1e-13)
    assert result.violations == 0 and len(result.infos) == len(ref)


def test_reference_window_is_padded_with_the_last_sample():
    ref = paper_sinusoid()
    short = Trajectory(ref.t[:5], ref.pose[:5], ref.pose_dot[:5], ref.pose_ddot[:5])
    ctrl = Replay(torch.full((1, 5, 6), 6.0, dtype=torch.float64))
    run_closed_loop(PLANT, ctrl, short)
    last = ctrl.seen[-1][1]
    assert last.pose.shape == (1, 3, 6)
    torch.testing.assert_close(last.pose[0, 1], short.pose[-1])
    torch.testing.assert_close(ctrl.seen[1][1].pose[0], short.pose[1:4])


@pytest.mark.slow
def test_disturbance_pulse_acts_on_its_leg_and_time_only():
    ref = hold_home(1.25)
    zero = torch.zeros(1, 6, dtype=torch.float64)
    static = inverse_dynamics(ref.pose[:1], zero, zero, PLANT)[:, None].repeat(1, len(ref), 1)
    plain = run_closed_loop(PLANT, Replay(static), ref)
    pushed = run_closed_loop(PLANT, Replay(static), ref, ClosedLoopConfig(disturbances=(PAPER_DISTURBANCE,)))
    before = int(round(1.0 / 0.01))
    torch.testing.assert_close(plain.pose[:, : before + 1], pushed.pose[:, : before + 1], rtol=0, atol=1e-12)
    assert (pushed.pose[:, -1] - plain.pose[:, -1]).abs().max() > 1e-3
    # The same pulse written as an explicit force change gives the same motion.
    manual = static.clone()
    manual[:, before:, 1] += 0.4  # the pulse lasts past the end of this 1.25 s run
    torch.testing.assert_close(run_closed_loop(PLANT, Replay(manual), ref).pose, pushed.pose, rtol=0, atol=1e-12)


def test_out_of_bound_and_nan_forces_are_counted_and_saturated():
    ref = hold_home(0.05)
    forces = torch.full((1, len(ref), 6), 6.0, dtype=torch.float64)
    forces[0, 0, 0] = 20.0
    forces[0, 1, 1] = -1.0
    forces[0, 2, 2] = float("nan")
    result = run_closed_loop(PLANT, Replay(forces), ref)
    assert result.violations == 3
    assert result.forces.min() >= 0.0 and result.forces.max() <= 16.0
    assert torch.isfinite(result.forces).all()


def test_measurement_noise_is_seeded_and_only_in_the_measurement():
    ref = hold_home(0.05)
    forces = torch.full((1, len(ref), 6), 6.0, dtype=torch.float64)
    cfg = ClosedLoopConfig(noise_pose=1e-3, seed=4)
    a, b = Replay(forces), Replay(forces)
    ra, rb = run_closed_loop(PLANT, a, ref, cfg), run_closed_loop(PLANT, b, ref, cfg)
    torch.testing.assert_close(a.seen[3][0].pose, b.seen[3][0].pose)
    torch.testing.assert_close(ra.pose, rb.pose, rtol=0, atol=0)
    noise = a.seen[3][0].pose - ra.pose[:, 3]
    assert 0 < noise.abs().max() < 1e-2
    torch.testing.assert_close(ra.pose, run_closed_loop(PLANT, Replay(forces), ref).pose)


def test_iae_is_the_mean_absolute_error():
    ref = hold_home(0.05)
    result = run_closed_loop(PLANT, Replay(torch.full((1, len(ref), 6), 6.0, dtype=torch.float64)), ref)
    torch.testing.assert_close(iae(result), (result.pose_ref - result.pose).abs().mean(-2))


@pytest.mark.parametrize("bad", [dict(leg=0, amplitude=1, start=0, end=1), dict(leg=2, amplitude=1, start=1, end=1)])
def test_bad_pulse_is_rejected(bad):
    with pytest.raises(ConfigError):
        Pulse(**bad)


def test_reference_at_another_rate_is_rejected():
    ref = paper_sinusoid(dt=0.02)
    with pytest.raises(ConfigError, match="dt"):
        run_closed_loop(PLANT, Replay(torch.zeros(1, len(ref), 6)), ref)


def test_a_run_that_leaves_the_workspace_stops_with_its_reason():
    ref = hold_home(2.0)
    pushes = torch.full((1, len(ref), 6), 16.0, dtype=torch.float64)
    with pytest.raises(Exception, match="leg"):
        run_closed_loop(PLANT, Replay(pushes), ref)
    result = run_closed_loop(PLANT, Replay(pushes), ref, stop_on_failure=True)
    assert result.failure is not None and "leg" in result.failure
    n = len(result.t)
    assert 1 < n < len(ref) and result.pose.shape == (1, n, 6) and result.forces.shape == (1, n, 6)


def test_controller_bank_rows_equal_separate_runs_and_failed_controllers_stop_being_called():
    from hcdrnn.control import ComputedTorqueController, ControllerBank, PIDController

    plant = default_params()
    ref = paper_sinusoid(0.01)
    ref = Trajectory(ref.t[:40], ref.pose[:40], ref.pose_dot[:40], ref.pose_ddot[:40], "short")
    pose = ref.pose.unsqueeze(0).repeat(2, 1, 1)
    two = Trajectory(ref.t, pose, ref.pose_dot.unsqueeze(0).repeat(2, 1, 1), ref.pose_ddot.unsqueeze(0).repeat(2, 1, 1))
    alone = [run_closed_loop(plant, c, ref) for c in (PIDController(plant), ComputedTorqueController(plant))]
    bank = ControllerBank({"pid": PIDController(plant), "ct": ComputedTorqueController(plant)}, rows=1)
    both = run_closed_loop(plant, bank, two, mask_failures=True)
    for row, single in enumerate(alone):
        torch.testing.assert_close(both.pose[row], single.pose[0], rtol=0, atol=1e-12)
    assert set(both.infos[0].extra["controllers"]) == {"pid", "ct"}

    calls = []

    class Falling:  # pushes its rows out of the workspace; must not be called once they are out
        horizon = 0

        def reset(self, batch=1):
            pass

        def step(self, measurement, reference):
            calls.append(measurement.t)
            return torch.full((measurement.pose.shape[0], 6), 16.0, dtype=torch.float64)

    mixed = ControllerBank({"pid": PIDController(plant), "falls": Falling()}, rows=1)
    result = run_closed_loop(plant, mixed, two, mask_failures=True)
    assert result.row_failures[0] is None and result.row_failures[1] is not None
    assert len(calls) < len(ref) and bool(result.valid[0].all())
    with pytest.raises(ConfigError, match="ControllerBank"):
        run_closed_loop(plant, mixed, ref, mask_failures=True)  # 1 row for a bank of 2
