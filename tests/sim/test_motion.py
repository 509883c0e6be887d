"""Trajectories are the ground truth of every accuracy test: they must be exactly self-consistent."""

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson

from dicvd.errors import DicvdError
from dicvd.sim import motion as mo
from dicvd.sim.camera import Pose, rotation_from_euler_deg

RATE_HZ = 20000.0  # integration check rate: Simpson error at this step is far below 1e-3 mm


def _rough_road(x, y):
    return 8.0 * np.sin(2 * np.pi * x / 1300.0) + 5.0 * np.sin(2 * np.pi * (0.7 * x + 0.3 * y) / 700.0)


def _integration_error_mm(tr: mo.Trajectory) -> float:
    vw = tr.velocity_world_m_s() * 1000.0
    err = 0.0
    for k, col in enumerate(("x_mm", "y_mm", "z_mm")):
        pos = getattr(tr, col)
        integ = pos[0] + cumulative_simpson(vw[:, k], x=tr.time_s, initial=0.0)
        err = max(err, float(np.abs(integ - pos).max()))
    return err


MANOEUVRES = {
    "setpoints_ramp": lambda: mo.straight_run(mo.speed_ramp(0.1, 120.0, 0.0, 2.0),
                                              mo.setpoints([0, 2, 5, 10, 15], 0.3, 0.1)),
    "braking": lambda: mo.straight_run(mo.braking(100.0, 10.0, 0.5, 8.0), 3.0),
    "circle": lambda: mo.steady_circle(mo.constant_speed(40.0), 25.0, 4.0),
    "sine_steer": lambda: mo.sine_steer(mo.constant_speed(60.0), 15.0, 1.0, 3.0),
    "slide_60": lambda: mo.slide(mo.constant_speed(20.0), 60.0, 0.2, 0.8),
    "slide_m120": lambda: mo.slide(mo.constant_speed(10.0), -120.0, 0.2, 0.8),
    "rough_road": lambda: mo.body_response(mo.straight_run(mo.speed_ramp(5.0, 40.0, 0.0, 2.0),
                                                           mo.setpoints([0, 10], 0.8, 0.2)), _rough_road, 2.1),
}


@pytest.mark.parametrize("name", sorted(MANOEUVRES))
def test_positions_are_integrals_of_velocities(name):
    m = MANOEUVRES[name]()
    tr = m.sample(np.arange(0.0, 2.0, 1.0 / RATE_HZ))
    assert _integration_error_mm(tr) < 0.01
    # slip angle is atan2(vy, vx) exactly, speed is hypot(vx, vy)
    assert np.array_equal(tr.slip_angle_deg, np.degrees(np.arctan2(tr.vy_m_s, tr.vx_m_s)))
    assert np.array_equal(tr.speed_m_s, np.hypot(tr.vx_m_s, tr.vy_m_s))


def test_resampling_gives_the_same_positions():
    m = MANOEUVRES["rough_road"]()
    fine = m.sample(np.arange(0.0, 2.0, 1e-4))
    coarse = m.sample(fine.time_s[::173])
    assert np.abs(coarse.x_mm - fine.x_mm[::173]).max() < 1e-6
    assert np.abs(coarse.y_mm - fine.y_mm[::173]).max() < 1e-6


def test_setpoints_held_exactly_and_transitions_smooth():
    levels = [0.0, 2.0, 5.0, 10.0, 15.0]
    m = MANOEUVRES["setpoints_ramp"]()
    t = np.arange(0.0, 2.0, 1e-3)
    tr = m.sample(t)
    for lv, a, b in mo.setpoint_windows(levels, 0.3, 0.1):
        sel = (t >= a) & (t <= b)
        assert sel.sum() > 100
        assert np.abs(tr.slip_angle_deg[sel] - lv).max() < 1e-12
    # the gimbal-style run stays on a straight line
    assert np.abs(tr.y_mm).max() < 1e-6
    assert np.all(np.abs(np.diff(tr.slip_angle_deg)) < 0.2)


def test_set_points_held_on_rough_road_too():
    m = MANOEUVRES["rough_road"]()
    t = np.arange(0.0, 2.0, 2e-3)
    tr = m.sample(t)
    assert np.ptp(tr.z_mm) > 2.0 and np.ptp(tr.roll_deg) > 0.05 and np.ptp(tr.pitch_deg) > 0.05
    hold = (t >= 1.0) & (t <= 1.8)
    assert np.abs(tr.slip_angle_deg[hold] - 10.0).max() < 1e-12


def test_large_slide_angles():
    tr = MANOEUVRES["slide_m120"]().sample(np.array([0.0, 0.6, 1.5]))
    assert tr.slip_angle_deg[0] == 0.0
    assert abs(tr.slip_angle_deg[-1] + 120.0) < 1e-12
    assert tr.vx_m_s[-1] < 0  # sliding backwards-sideways
    tr = MANOEUVRES["slide_60"]().sample(np.array([1.5]))
    assert abs(tr.slip_angle_deg[0] - 60.0) < 1e-12


def test_circle_yaw_rate_and_radius():
    tr = MANOEUVRES["circle"]().sample(np.linspace(0.0, 3.0, 301))
    v = 40.0 / 3.6
    assert np.allclose(tr.yaw_rate_deg_s, np.degrees(v / 25.0), atol=1e-9)
    # centre of the circle at (0, R) for a left turn starting at the origin heading +x (course 0)
    r = np.hypot(tr.x_mm, tr.y_mm - 25_000.0)
    assert np.abs(r - 25_000.0).max() < 1e-6


def test_body_rates_match_rotation_derivative():
    m = MANOEUVRES["rough_road"]()
    t = np.arange(0.5, 1.5, 0.05)
    dt = 1e-6
    Ra, Rb = m.sample(t - dt).rotations(), m.sample(t + dt).rotations()
    tr = m.sample(t)
    R = tr.rotations()
    # skew(w_body) = R^T dR/dt
    W = np.einsum("nji,njk->nik", R, (Rb - Ra) / (2 * dt))
    w = np.degrees(np.column_stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]]))
    got = np.column_stack([tr.roll_rate_deg_s, tr.pitch_rate_deg_s, tr.yaw_rate_deg_s])
    assert np.abs(w - got).max() < 1e-4


def test_rotations_match_camera_module():
    tr = MANOEUVRES["rough_road"]().sample(np.array([1.234]))
    R = rotation_from_euler_deg(tr.roll_deg[0], tr.pitch_deg[0], tr.yaw_deg[0])
    assert np.allclose(tr.rotations()[0], R, atol=1e-15)


def test_camera_poses_follow_the_mount():
    m = mo.straight_run(mo.constant_speed(36.0), 0.0)
    tr = m.sample(np.array([0.0, 0.5]))
    poses = mo.camera_poses(tr, mo.Mount(300.0))
    ref = Pose.looking_down(300.0, x_mm=5000.0)
    assert np.allclose(poses[1].R_world_cam, ref.R_world_cam)
    assert np.allclose(poses[1].t_world_mm, ref.t_world_mm)
    # a world point on the ground below the camera projects onto the optical axis
    pc = poses[1].to_cam(np.array([[5000.0, 0.0, 0.0]]))
    assert np.allclose(pc, [[0.0, 0.0, 300.0]])
    # yawed vehicle: the image top (camera -y) points along the vehicle's x axis
    tr = mo.straight_run(10.0, 30.0).sample(np.array([0.0]))
    p = mo.camera_poses(tr, mo.Mount(300.0))[0]
    assert np.allclose(-p.R_world_cam[:, 1], [np.cos(np.radians(-30)), np.sin(np.radians(-30)), 0.0])


def test_camera_height_on_rough_road():
    m = MANOEUVRES["rough_road"]()
    tr = m.sample(np.linspace(0.0, 2.0, 50))
    h = mo.camera_height_above_ground(tr, mo.Mount(300.0), _rough_road)
    assert 280.0 < h.min() < h.max() < 320.0


def test_wheel_slip_ratio_kinematics():
    wm = mo.braked_wheel(mo.constant_speed(20.0), mo.WheelParams(), slip_max=-0.2, t_start_s=0.5, t_ramp_s=1.0,
                         osc_amplitude=0.01, osc_hz=8.0)
    t = np.arange(0.0, 3.0, 1.0 / RATE_HZ)
    st = wm.states(t)
    assert np.allclose(st.slip_ratio, -(st.v_road_m_s - st.v_tyre_m_s) / st.v_road_m_s, rtol=0, atol=1e-15)
    assert np.allclose(st.v_tyre_m_s, st.omega_rad_s * st.rolling_radius_mm / 1000.0, rtol=1e-14)
    assert abs(st.slip_ratio[t < 0.5]).max() < 1e-15
    assert abs(st.slip_ratio[-1] + 0.2) < 0.011
    # rolling radius changes (load transfer and bounce)
    assert np.ptp(st.rolling_radius_mm) > 2.0
    # angle is the integral of omega
    ang = cumulative_simpson(st.omega_rad_s, x=t, initial=0.0)
    assert np.abs(ang - st.angle_rad).max() < 1e-7


@pytest.mark.parametrize("call, word", [
    (lambda: mo.constant_speed(-1.0), "speed_km_h"),
    (lambda: mo.speed_ramp(10.0, -5.0, 0.0, 1.0), "v1_km_h"),
    (lambda: mo.braking(10.0, 0.0, 0.0, 0.0), "decel_m_s2"),
    (lambda: mo.Mount(-10.0), "height_mm"),
    (lambda: mo.Mount(0.0), "height_mm"),
    (lambda: mo.setpoints([0, 1], hold_s=0.0, transition_s=0.1), "hold_s"),
    (lambda: mo.steady_circle(10.0, 0.0), "radius_m"),
    (lambda: mo.slide(10.0, 200.0, 0.0, 1.0), "slip_deg"),
    (lambda: mo.Steps((0.0, 0.0), (1.0, 2.0)), "knots_s"),
    (lambda: mo.Motion(mo.Constant(-2.0)).sample([0.0]), "speed_m_s"),
    (lambda: mo.wheel_states([0.0], 0.0, 0.0, 300.0), "v_road_m_s"),
])
def test_impossible_parameters_refused(call, word):
    with pytest.raises(DicvdError, match=word):
        call()
