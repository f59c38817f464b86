"""
Validation of the TOM criterion against an independent physics engine (MuJoCo).

Each robot is rebuilt in MuJoCo from its URDF by MuJoCo's own parser (``mujoco_sim``), stood on
one small sphere per contact point and simulated with its arms servoed through fast motions,
carrying payloads.  At every sample MuJoCo's own state (q, q̇, q̈ of the monitored joints and
the free base's motion, converted to the base frame) is fed to the core, and the core's TOM_i
is compared with the moment that MuJoCo's ground actually exerts about axis i.  On flat ground
that moment is exactly Σ_k N_k d_ik over the contacts k not on the axis, whatever the
solver's force distribution: friction lies in the ground plane and has no moment about an
in-plane axis.  The tests also compare with the full ground wrench summed from MuJoCo's
contact forces (normal and friction, at MuJoCo's contact points), which holds at any tilt.

The motions: fast sinusoids on every monitored joint on fixed ground; the same on a plate that
translates and yaws under the robot (base velocity, acceleration and rotation all non-zero);
static postures; and a TIAGo++ that snaps its arms out with its rated payloads, lifts its
wheels and falls over, where the core's φ must reach 0 no later than the wheels lift.
"""

from pathlib import Path
import time

from mujoco_sim import contact_distances, MujocoTwin, PAYLOAD_INERTIA, Samples
import numpy as np
import pinocchio as pin
import pytest

from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult

CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config' / 'robots'
TOLERANCE = 0.02          # |TOM_i^core - TOM_i^MuJoCo| <= TOLERANCE * TOM_norm (the issue)
STATIC_TOLERANCE = 0.005  # the same, robot standing still
WRENCH_TOLERANCE = 1e-3   # core vs MuJoCo's full contact wrench, any tilt [× TOM_norm]
FLAT_TILT = 1e-3          # [rad] flat-ground premise of Σ N_k d_ik for the motion tests
TIP_FLAT_TILT = 0.02      # [rad] the same, tip-over test (up to the fall)
LIFT_FORCE = 1e-3         # [N] a contact carrying less has lifted off
PAYLOAD_COM = (0.0, 0.0, 0.05)   # [m] payload centre of mass in the end-effector frame

# Per robot: payload per arm [kg], and fast joint motions q0 + A (1 - cos 2π f t) from a
# reference posture (amplitudes A [rad, m], frequencies f [Hz], robot.joint_names order).
ROBOTS = {
    'reference_dual_arm': {
        'payload': 5.0, 'posture': 'zero',
        'amplitude': [0.86, 0.43, 0.58, 0.72, 0.72, 0.86] * 2,
        'frequency': [0.45, 0.5, 0.6, 0.8, 0.7, 0.9, 0.5, 0.45, 0.55, 0.85, 0.75, 0.6],
        'platform_scale': 0.6, 'static_postures': ['home', 'zero', 'random']},
    'tiago_dual': {
        'payload': 2.0, 'posture': 'home',
        'amplitude': [0.6, 0.48, 0.6, 0.6, 0.6, 0.6, 0.6] * 2 + [0.09],
        'frequency': [0.45, 0.5, 0.6, 0.8, 0.55, 0.9, 0.75, 0.5, 0.45, 0.55, 0.85, 0.75, 0.6,
                      0.7, 0.5],
        'platform_scale': 0.65, 'static_postures': ['home', 'reach_out', 'random']},
}
# Moving plate: (x [m], y [m], yaw [rad]) = P (1 - cos 2π f t); the robot stands off its centre.
PLATE_AMPLITUDE = [0.1, 0.1, 0.5]
PLATE_FREQUENCY = [0.5, 0.4, 0.3]
PLATE_POSITION = (0.4, 0.2)


def cosine_trajectory(q0, amplitude, frequency):
    """Return t -> (q, q̇, q̈) of q0 + A (1 - cos ωt): starts at rest at q0."""
    q0 = np.asarray(q0, dtype=float)
    amplitude = np.asarray(amplitude, dtype=float)
    omega = 2.0 * np.pi * np.asarray(frequency, dtype=float)

    def trajectory(t):
        return (q0 + amplitude * (1.0 - np.cos(omega * t)),
                amplitude * omega * np.sin(omega * t),
                amplitude * omega ** 2 * np.cos(omega * t))
    return trajectory


def minimum_jerk(q0, q1, duration):
    """Return t -> (q, q̇, q̈) of a minimum-jerk move from q0 to q1 in ``duration`` [s]."""
    q0 = np.asarray(q0, dtype=float)
    delta = np.asarray(q1, dtype=float) - q0

    def trajectory(t):
        s = min(max(t / duration, 0.0), 1.0)
        blend = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
        rate = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / duration
        curve = (60 * s - 180 * s ** 2 + 120 * s ** 3) / duration ** 2
        return q0 + delta * blend, delta * rate, delta * curve
    return trajectory


def load(name: str, payload: float = 0.0):
    """Return the robot, its evaluator and the payload set on every arm (core side)."""
    robot = RobotModel.load(CONFIG_DIR / f'{name}.yaml')
    evaluator = StabilityEvaluator(robot)
    for arm in robot.payloads:
        evaluator.set_payload(arm, payload, PAYLOAD_COM)
    return robot, evaluator


def posture(robot: RobotModel, name: str, seed: int = 7) -> np.ndarray:
    """Return a named reference posture, or a reproducible random one around ``home``."""
    if name != 'random':
        return robot.posture(name)
    rng = np.random.default_rng(seed)
    q = robot.posture('home') + rng.uniform(-0.6, 0.6, robot.n_joints)
    for k, joint in enumerate(robot.joint_names):
        if joint == 'torso_lift_joint':
            q[k] = rng.uniform(0.05, 0.3)
    return q


def core(evaluator: StabilityEvaluator, samples: Samples) -> StabilityResult:
    """Return the core's evaluation of MuJoCo's states."""
    return evaluator.evaluate_batch(samples.q, samples.dq, samples.ddq, samples.twist,
                                    samples.accel, samples.gravity)


def mujoco_tom(robot: RobotModel, samples: Samples) -> np.ndarray:
    """Return the (N, n) flat-ground restoring moments Σ_k N_k d_ik from MuJoCo [N·m]."""
    return samples.normal_forces @ contact_distances(robot)


def compare(robot, evaluator, samples, result, label):
    """Print and return the per-sample errors (fractions of TOM_norm) of the core's TOM."""
    norm = evaluator.tom_norm
    nominal = np.abs(result.tom - mujoco_tom(robot, samples)).max(axis=1) / norm
    full = np.abs(result.tom - samples.wrench @ robot.polygon.plucker.T).max(axis=1) / norm
    normal = np.abs(result.contact_wrench @ np.concatenate([robot.polygon.normal, np.zeros(3)])
                    - samples.normal_forces.sum(axis=1))
    static = evaluator.evaluate_batch(samples.q, gravity=samples.gravity)
    dynamic = np.abs(result.tom - static.tom).max() / norm
    print(f'\n{label}: {len(samples)} samples; worst |TOM_core - ΣN·d| = {nominal.max():.2e} '
          f'TOM_norm (at t = {samples.time[nominal.argmax()]:.4f} s), vs full MuJoCo wrench '
          f'{full.max():.2e}; |ν·f - ΣN| ≤ {normal.max():.2e} N; φ in '
          f'[{result.margin.min():.3f}, {result.margin.max():.3f}]; dynamic share of TOM up '
          f'to {dynamic:.2f} TOM_norm; tilt ≤ {samples.tilt.max():.1e} rad; '
          f'|q̇| ≤ {np.abs(samples.dq).max():.1f}')
    return nominal, full, normal, dynamic


@pytest.mark.parametrize('name', list(ROBOTS))
def test_mujoco_model_matches_urdf(name):
    """The URDF as MuJoCo parses it has the core's mass and joint-space inertia."""
    for payload in (0.0, ROBOTS[name]['payload']):
        robot, _ = load(name, payload)
        twin = MujocoTwin(robot)
        assert twin.robot_mass == pytest.approx(robot.total_mass, abs=1e-9)
    # Kinetic energy: with the base at the world origin, MuJoCo's free-joint velocity
    # [v_w; ω_b] is the core's twist, so both joint-space inertias must agree, up to the
    # payloads' 1e-7 kg·m² (the core's are points) and the inertias MuJoCo would not accept.
    slack = 2 * PAYLOAD_INERTIA * len(robot.payloads) + sum(twin.inertia_changes.values())
    data = robot.model.createData()
    index = np.concatenate([np.arange(6), robot.v_index])
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = posture(robot, 'home') + rng.uniform(-1.0, 1.0, robot.n_joints)
        inertia = pin.crba(robot.model, data, robot.configuration(q))
        inertia = np.triu(inertia) + np.triu(inertia, 1).T
        difference = np.abs(twin.mass_matrix(q) - inertia[np.ix_(index, index)]).max()
        assert difference <= slack + 1e-9 * np.abs(inertia).max()


@pytest.mark.parametrize('name,which', [(name, which) for name in ROBOTS
                                        for which in ROBOTS[name]['static_postures']])
def test_static_tom_matches_mujoco(name, which):
    """Standing still, TOM_i is Σ N_k d_ik of MuJoCo's settled contact forces."""
    robot, evaluator = load(name, ROBOTS[name]['payload'])
    twin = MujocoTwin(robot)
    q0 = posture(robot, which)
    twin.reset(q0)
    samples = twin.run(cosine_trajectory(q0, 0.0, 0.0), 0.05, every=10, settle=0.4)
    result = core(evaluator, samples)
    nominal, full, _, _ = compare(robot, evaluator, samples, result, f'{name} static {which}')
    assert result.margin.min() > 0.05, 'the posture should be statically stable'
    assert nominal.max() <= STATIC_TOLERANCE
    assert full.max() <= WRENCH_TOLERANCE
    still = evaluator.evaluate_batch(samples.q, gravity=samples.gravity)
    reference = mujoco_tom(robot, samples)
    assert np.abs(still.tom - reference).max() <= STATIC_TOLERANCE * evaluator.tom_norm


def _check_motion(robot, evaluator, samples, label, min_speed):
    result = core(evaluator, samples)
    nominal, full, normal, dynamic = compare(robot, evaluator, samples, result, label)
    # The scenario really is fast and dynamic, and the premise of Σ N·d holds: flat ground.
    per_arm = [np.abs(samples.dq[:, robot.joint_names.index(arm.joints[k])]).max()
               for arm in robot.config.arms for k in range(3)]
    assert min(per_arm) >= min_speed, f'joints 1-3 should move fast, peak |q̇| {per_arm}'
    assert dynamic >= 0.3, 'motion too gentle to test the dynamic terms'
    assert samples.tilt.max() <= FLAT_TILT, 'the robot rocked: flat-ground premise broken'
    # The criterion, at every sample; then the full wrench and the normal force.
    worst = int(nominal.argmax())
    assert nominal.max() <= TOLERANCE, \
        f'TOM mismatch {nominal.max():.3f} TOM_norm at t = {samples.time[worst]:.4f} s'
    assert full.max() <= WRENCH_TOLERANCE
    weight = robot.total_mass * np.linalg.norm(samples.gravity[0])
    assert normal.max() <= 1e-3 * weight


@pytest.mark.parametrize('name', list(ROBOTS))
def test_fast_arm_motion_matches_mujoco(name):
    """Arms swung fast with payloads on fixed ground: every TOM_i within 2 % of TOM_norm."""
    spec = ROBOTS[name]
    robot, evaluator = load(name, spec['payload'])
    twin = MujocoTwin(robot)
    q0 = robot.posture(spec['posture'])
    twin.reset(q0)
    samples = twin.run(cosine_trajectory(q0, spec['amplitude'], spec['frequency']), 2.0,
                       every=2)
    _check_motion(robot, evaluator, samples, f'{name} fast arms', min_speed=1.0)


@pytest.mark.parametrize('name', list(ROBOTS))
def test_arm_motion_on_moving_platform_matches_mujoco(name):
    """Arms moving while the ground plate translates and yaws: base motion is fed too."""
    spec = ROBOTS[name]
    robot, evaluator = load(name, spec['payload'])
    twin = MujocoTwin(robot, moving_ground=True)
    q0 = robot.posture(spec['posture'])
    twin.reset(q0, PLATE_POSITION)
    amplitude = spec['platform_scale'] * np.asarray(spec['amplitude'])
    samples = twin.run(cosine_trajectory(q0, amplitude, spec['frequency']), 2.0, every=2,
                       ground=cosine_trajectory(np.zeros(3), PLATE_AMPLITUDE, PLATE_FREQUENCY))
    assert np.abs(samples.twist[:, 5]).max() > 0.5, 'the base should turn'
    assert np.linalg.norm(samples.twist[:, :2], axis=1).max() > 0.3, 'the base should move'
    assert np.linalg.norm(samples.accel[:, :2], axis=1).max() > 0.5, 'and accelerate'
    _check_motion(robot, evaluator, samples, f'{name} moving platform', min_speed=0.5)


def tipped_axes(robot: RobotModel, samples: Samples) -> np.ndarray:
    """Return (N, n) flags: every contact not on axis i has lifted off (MuJoCo)."""
    off_axis = contact_distances(robot) != 0.0                  # (m, n)
    lifted = samples.normal_forces <= LIFT_FORCE                # (N, m)
    return np.all(lifted[:, :, None] | ~off_axis[None], axis=1)


def test_tip_over_is_predicted_no_later_than_the_wheels_lift():
    """
    TIAGo++ snaps both arms out carrying its rated 2 kg payloads, and falls over.

    The arms go from ``home`` to ``reach_out`` (torso up) in 0.8 s, peaking at about twice
    TIAGo's rated joint speeds (the twin has no speed or effort limits): the reaction first
    lifts the wheels and front casters (the robot rocks back on its rear casters), then slams
    it forward onto its front casters and over them until it lies on its face.  Whenever
    MuJoCo's contacts off an axis all lift, the core's φ must already be within the 2 % band
    of 0, with that axis critical.
    """
    robot, evaluator = load('tiago_dual', 2.0)
    twin = MujocoTwin(robot)
    q0, q1 = robot.posture('home'), robot.posture('reach_out')
    twin.reset(q0)
    start = time.perf_counter()
    samples = twin.run(minimum_jerk(q0, q1, 0.8), 1.5, every=1)
    elapsed = time.perf_counter() - start
    result = core(evaluator, samples)
    tipped = tipped_axes(robot, samples)
    before = np.vstack([np.zeros((1, tipped.shape[1]), dtype=bool), tipped[:-1]])
    touching = samples.normal_forces.max(axis=1) > LIFT_FORCE
    # Lift-offs: axis i's off-axis contacts all lift, the robot still standing on that axis
    # and nearly level (later, the fall is under way: contacts bounce off and on).
    lift_offs = [(j, i) for j, i in np.argwhere(tipped & ~before)
                 if touching[j] and samples.tilt[j] <= 0.1]
    assert lift_offs, 'MuJoCo never lifted the wheels'
    assert samples.tilt.max() > 0.8, 'the robot should really fall over'
    assert result.margin[0] > 0.5, 'it starts well inside the stable region'

    t0 = samples.time[0]
    print(f'\ntip-over ({len(samples)} samples in {elapsed:.2f} s), '
          f'max tilt {samples.tilt.max():.2f} rad:')
    for j, i in lift_offs:
        alarm = j
        while alarm > 0 and result.margins[alarm - 1, i] <= TOLERANCE:
            alarm -= 1
        print(f'  contacts off axis {i} lift at t = {samples.time[j] - t0:.4f} s; core '
              f'φ_{i} <= {TOLERANCE} since t = {samples.time[alarm] - t0:.4f} s; then φ = '
              f'{result.margin[j]:.2e}, critical axis {result.critical_axis[j]}')
        assert result.margin[j] <= TOLERANCE
        # an axis it rocks about is critical: by value, so that a tie may go either way
        assert result.margins[j, tipped[j]].min() <= result.margin[j] + 1e-12

    # While the robot is still nearly level (tilt <= 0.02 rad) Σ N·d is the ground's moment and
    # the 2 % criterion holds at every sample; beyond, friction, now out of the base plane, has
    # a moment too: there the full contact wrench is the reference, the fall included.
    flat = samples.tilt <= TIP_FLAT_TILT
    nominal = np.abs(result.tom - mujoco_tom(robot, samples)).max(axis=1) / evaluator.tom_norm
    full = (np.abs(result.tom - samples.wrench @ robot.polygon.plucker.T).max(axis=1)
            / evaluator.tom_norm)
    print(f'  worst |TOM_core - ΣN·d| {nominal[flat].max():.2e} TOM_norm '
          f'(tilt <= {TIP_FLAT_TILT} rad), '
          f'vs full MuJoCo wrench {full.max():.2e}')
    assert nominal[flat].max() <= TOLERANCE
    assert full.max() <= WRENCH_TOLERANCE
