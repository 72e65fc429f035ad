"""The Digit-like humanoid, built procedurally with ``mujoco.MjSpec`` from tables of public numbers.

Facts and their sources: ``data_cards/robot.md``. No third-party XML or
meshes are used. The default variant has open-chain legs with the springs welded and the passive tarsus coupled to
the knee by a joint equality (``tarsus = c0 - knee``, c0 = -0.0025 rad with ``ref = q_nom``): nq 29, nv 28,
26 independent DoF, 20 ``<position>`` servos in Agility's motor order with the toe A/B slots holding toe
pitch/roll.

Conventions: SI units, radians. Every body frame is world-aligned at the nominal pose, its origin is its joint
anchor, and every hinge has ``ref = q_nom``, so ``qpos0`` is the nominal pose in the Agility sign convention
(right side = negated left side for a mirror-symmetric pose).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from ntp_lite.config import ConfigError, Presets, atomic_write_text, param
from ntp_lite.layout import ARM_JOINTS, JOINT_NAMES, LEG_ACTUATED, SIDES  # noqa: F401

LEG_JOINTS = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "tarsus", "toe_pitch", "toe_roll")
#: The 20 actuated joints in Agility motor-slot order: action, ctrl and observation order (``ntp_lite.layout``).
ACTUATED_JOINTS: tuple[str, ...] = JOINT_NAMES
TARSUS_JOINTS = ("left_tarsus", "right_tarsus")
FOOT_SITES = ("left_foot_mid", "right_foot_mid")
HAND_SITES = ("left_hand", "right_hand")
FOOT_GEOMS = ("left_foot", "right_foot")
TORSO_BODY = "torso"
IMU_SITE = "imu"
KEYFRAME = "stand"

#: c0 of the coupling tarsus = c0 - knee for the kit's ref convention: -0.2315 + 0.2290 (left side).
TARSUS_C0 = -0.0025

# ---------------------------------------------------------------------------------------------------------------
# Tables (left side). Anchors/axes: world coordinates at the nominal pose, relative to the torso origin.
# name: (parent body, anchor, axis, range_deg, q_nom)
_JOINTS_L = {
    "hip_roll": ("torso", (-0.0010, 0.0910, 0.0000), (-1.0, 0.0, 0.0), (-60, 60), 0.3330),
    "hip_yaw": ("hip_roll_link", (-0.0450, 0.0931, -0.0505), (0.0, 0.0422, -0.9991), (-40, 40), -0.0266),
    "hip_pitch": ("hip_yaw_link", (-0.0451, 0.1000, -0.1182), (-0.0266, 0.9988, 0.0422), (-60, 90), 0.1924),
    "knee": ("thigh", (0.0221, 0.1015, -0.2178), (0.0266, -0.9988, -0.0422), (-80, 58.4), 0.2290),
    "tarsus": ("shin", (-0.2652, 0.1111, -0.6269), (0.0266, -0.9988, -0.0422), (-50.3, 71.6), -0.2315),
    "toe_pitch": ("tarsus", (0.0053, 0.1313, -0.9342), (0.0266, -0.9988, -0.0422), (-44, 34), -0.0035),
    "toe_roll": ("toe_pitch_link", (0.0053, 0.1313, -0.9342), (0.8788, 0.0033, 0.4772), (-37, 33), -0.0555),
    "shoulder_roll": ("torso", (-0.0010, 0.1200, 0.4000), (-1.0, 0.0, 0.0), (-75, 75), -0.1055),
    "shoulder_pitch": ("shoulder_roll_link", (-0.0565, 0.1088, 0.3976), (0.0, 0.9780, 0.2087), (-145, 145), 0.8949),
    "shoulder_yaw": ("upper_arm", (-0.0745, 0.2408, 0.2581), (-0.1092, 0.2075, -0.9721), (-100, 100), -0.0086),
    "elbow": ("shoulder_yaw_link", (-0.0951, 0.3168, 0.0863), (-0.0086, 0.9777, 0.2096), (-77.5, 77.5), 0.3448),
}
# child body of each joint
_JOINT_BODY = {
    "hip_roll": "hip_roll_link", "hip_yaw": "hip_yaw_link", "hip_pitch": "thigh", "knee": "shin",
    "tarsus": "tarsus", "toe_pitch": "toe_pitch_link", "toe_roll": "foot",
    "shoulder_roll": "shoulder_roll_link", "shoulder_pitch": "upper_arm", "shoulder_yaw": "shoulder_yaw_link",
    "elbow": "forearm",
}
# body: (mass, com rel. body origin, (Ixx, Iyy, Izz, Ixy, Ixz, Iyz)) — linkage parts lumped (47.925 kg)
_BODIES_L = {
    "torso": (15.028, (0.0016, 0.0002, 0.2593), (0.37591, 0.34419, 0.09873, -0.00009, 0.00850, 0.00007)),
    "hip_roll_link": (0.915, (-0.0314, 0.0003, -0.0020), (0.00077, 0.00115, 0.00102, 0.0, -0.00001, 0.0)),
    "hip_yaw_link": (0.819, (0.0, -0.0002, -0.0421), (0.00163, 0.00193, 0.00077, -0.00001, 0.0, 0.0)),
    "thigh": (6.244, (0.0332, 0.0418, -0.0482), (0.02639, 0.03389, 0.01856, -0.00086, 0.01014, 0.00094)),
    "shin": (2.301, (-0.0621, 0.0004, -0.1237), (0.03207, 0.05722, 0.02707, 0.00005, -0.02250, 0.00128)),
    "tarsus": (2.002, (0.0436, 0.0042, -0.0875), (0.01779, 0.02974, 0.01353, -0.00087, 0.01358, 0.00106)),
    "toe_pitch_link": (0.044, (-0.0001, 0.0, -0.0001), (8e-6, 5e-6, 4e-6, 0.0, 0.0, 0.0)),
    "foot": (0.531, (-0.0070, -0.0002, -0.0358), (0.00054, 0.00187, 0.00191, 0.0, -0.00002, 0.0)),
    "shoulder_roll_link": (0.535, (-0.0234, -0.0032, -0.0006),
                           (0.00030, 0.00075, 0.00070, -0.00004, -0.00001, 0.00001)),
    "upper_arm": (1.440, (-0.0068, 0.0850, -0.0448), (0.00670, 0.00479, 0.00313, 0.00033, -0.00045, 0.00260)),
    "shoulder_yaw_link": (1.065, (-0.0125, 0.0218, -0.1113), (0.00689, 0.00674, 0.00101, 0.00014, -0.00067, 0.00126)),
    "forearm": (0.551, (0.0713, 0.0003, -0.0831), (0.00559, 0.00965, 0.00424, -0.00008, 0.00460, 0.00010)),
}
# joint: (armature, damping, frictionloss) (toe armature 0 as validated with the teacher)
_PASSIVE = {
    "hip_roll": (0.17382, 1.0, 1.0), "hip_yaw": (0.06790, 1.0, 1.0), "hip_pitch": (0.12047, 1.0, 0.5),
    "knee": (0.12047, 1.0, 0.5), "tarsus": (0.0, 0.1, 0.0), "toe_pitch": (0.0, 0.1, 0.0), "toe_roll": (0.0, 0.1, 0.0),
    "shoulder_roll": (0.17382, 2.0, 2.0), "shoulder_pitch": (0.17382, 2.0, 2.0), "shoulder_yaw": (0.06790, 2.0, 2.0),
    "elbow": (0.17382, 2.0, 2.0),
}
# actuated joint: (kp, kv, force limit)
SERVO_GAINS = {
    "hip_roll": (600.0, 30.0, 126.7), "hip_yaw": (400.0, 20.0, 79.2), "hip_pitch": (600.0, 30.0, 216.9),
    "knee": (800.0, 30.0, 231.3), "toe_pitch": (300.0, 8.0, 80.0), "toe_roll": (100.0, 4.0, 24.0),
    "shoulder_roll": (200.0, 10.0, 126.7), "shoulder_pitch": (200.0, 10.0, 126.7),
    "shoulder_yaw": (200.0, 10.0, 79.2), "elbow": (200.0, 10.0, 126.7),
}
# collision capsules between consecutive anchors: body -> (from joint anchor, to point, radius)
_CAPSULES_L = {
    "thigh": ("hip_pitch", "knee", 0.05),
    "shin": ("knee", "tarsus", 0.03),
    "tarsus": ("tarsus", "toe_pitch", 0.025),
    "upper_arm": ("shoulder_pitch", "shoulder_yaw", 0.03),
    "forearm": ("elbow", (0.137, 0.325, -0.180), 0.03),
}
_FOOT_HALF = (0.1175, 0.040, 0.0115)
_FOOT_CENTRE_FROM_TOE = (-0.0016, 0.0, -0.0545)
_FOOT_MID_L = (0.0188, 0.1309, -1.0002)
_HAND_L = (0.137, 0.325, -0.180)
_CONTACT_FRICTION = (1.0, 0.005, 0.0001)


@dataclass(frozen=True)
class RobotConfig(Presets):
    """Options of the builder. Everything the later variants randomize is a field here.

    variant: only ``"default"`` (open-chain legs, springs welded, tarsus coupled) is built and validated.
    leg_scale: scales every leg segment below the hip pitch (thigh, shin, tarsus, foot offsets) [-].
    floor_solref: floor contact (time constant [s], damping ratio [-]); the floor has priority 1 so it wins.
    floor_solimp: floor contact impedance (d_min, d_max, width [m], midpoint, power); ``None`` = MuJoCo default.
    floor_friction: floor (slide, torsion, roll) friction.
    timestep: physics step [s]. iterations: Newton solver iterations.
    """

    variant: str = "default"
    leg_scale: float = param(1.0, ge=0.8, le=1.2)
    floor_solref: tuple[float, float] = param((0.005, 1.0), gt=0, length=2)
    floor_solimp: tuple[float, float, float, float, float] | None = param(None, length=5, optional=True)
    floor_friction: tuple[float, float, float] = param(_CONTACT_FRICTION, ge=0, length=3)
    timestep: float = param(0.001, gt=0, le=0.002, unit="s")
    iterations: int = param(50, ge=1, integer=True)

    VARIANTS = ("default",)

    def _cross_checks(self):
        if self.variant not in self.VARIANTS:
            raise ConfigError(f"RobotConfig.variant: unknown variant {self.variant!r}; expected one of {self.VARIANTS}")
        if self.floor_solref[0] < 2 * self.timestep:
            raise ConfigError(f"RobotConfig.floor_solref: time constant {self.floor_solref[0]} < 2*timestep "
                              f"{2 * self.timestep}")


# ---------------------------------------------------------------------------------------------------------------
_M = np.diag([1.0, -1.0, 1.0])


def _mirror_vec(v, side):
    v = np.asarray(v, float)
    return v if side == "left" else _M @ v


def _leg_anchor(name: str, side: str, scale: float) -> np.ndarray:
    """Anchor of a leg/arm joint for ``side`` with leg segments below the hip pitch scaled by ``scale``."""
    order = ["hip_pitch", "knee", "tarsus", "toe_pitch"]
    p = np.array(_JOINTS_L[name][1])
    if name in order[1:] or name == "toe_roll":
        idx = order.index(name) if name != "toe_roll" else 3
        base = np.array(_JOINTS_L["hip_pitch"][1])
        acc = base.copy()
        for a, b in zip(order[:idx], order[1 : idx + 1], strict=True):
            acc += scale * (np.array(_JOINTS_L[b][1]) - np.array(_JOINTS_L[a][1]))
        p = acc
    return _mirror_vec(p, side)


def _joint_range(name: str, side: str) -> tuple[float, float]:
    lo, hi = np.deg2rad(_JOINTS_L[name][3])
    return (lo, hi) if side == "left" else (-hi, -lo)


def nominal_qpos_joint(name: str) -> float:
    """Nominal (reset) value of joint ``name`` such as ``"right_knee"`` [rad]."""
    side, base = name.split("_", 1)
    q = _JOINTS_L[base][4]
    return q if side == "left" else -q


def build_spec(cfg: RobotConfig | None = None) -> mujoco.MjSpec:
    """The model as an ``MjSpec`` (edit it before compiling if you like)."""
    cfg = cfg or RobotConfig.default()
    s = mujoco.MjSpec()
    s.modelname = "ntp_lite_digit"
    s.compiler.degree = False  # radians before anything is added
    s.compiler.autolimits = True
    s.option.timestep = cfg.timestep
    s.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    s.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    s.option.iterations = cfg.iterations
    s.option.gravity = [0.0, 0.0, -9.81]
    s.visual.quality.shadowsize = 1024  # the 4096 default costs ~0.4 s per frame on a CPU renderer

    _add_world(s, cfg)
    torso = s.worldbody.add_body(name=TORSO_BODY, pos=[0, 0, 1.0])
    torso.add_freejoint(name="base")
    _set_inertial(torso, TORSO_BODY, "left")
    torso.add_site(name=IMU_SITE, pos=[0, 0, 0], size=[0.01, 0, 0])
    _collide(torso.add_geom(name="torso", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.0975, 0.087, 0.245],
                            pos=[0.008, 0, 0.21], rgba=[0.3, 0.3, 0.35, 1]))
    _collide(torso.add_geom(name="head", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.05, 0.0325, 0],
                            pos=[0.02, 0, 0.49], rgba=[0.2, 0.2, 0.25, 1]))
    torso.add_camera(name="track", pos=[0.0, -3.0, 0.2], xyaxes=[1, 0, 0, 0, 0, 1],
                     mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)

    bodies = {}
    for side in SIDES:  # legs first (torso -> left leg -> right leg -> arms)
        _build_chain(torso, side, LEG_JOINTS, cfg, bodies)
    for side in SIDES:
        _build_chain(torso, side, ARM_JOINTS, cfg, bodies)

    _add_feet(s, bodies)
    _add_drives_and_sensors(s)

    # keyframe `stand`: soles 0.5 mm above the floor
    sole = _leg_anchor("toe_pitch", "left", cfg.leg_scale)[2] + _FOOT_CENTRE_FROM_TOE[2] - _FOOT_HALF[2]
    z0 = -sole + 0.0005
    torso.pos = [0, 0, z0]
    qj = [nominal_qpos_joint(f"{side}_{j}") for side in SIDES for j in LEG_JOINTS]
    qj += [nominal_qpos_joint(f"{side}_{j}") for side in SIDES for j in ARM_JOINTS]
    s.add_key(name=KEYFRAME, qpos=[0, 0, z0, 1, 0, 0, 0, *qj], ctrl=[nominal_qpos_joint(j) for j in ACTUATED_JOINTS])
    return s


def _add_world(s: mujoco.MjSpec, cfg: RobotConfig) -> None:
    """Visuals (a sky and a checker floor so videos show motion), the floor plane with its contact parameters, a
    light."""
    s.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                  rgb1=[0.55, 0.7, 0.9], rgb2=[0.1, 0.12, 0.15], width=64, height=64)
    s.add_texture(name="checker", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                  rgb1=[0.75, 0.75, 0.75], rgb2=[0.6, 0.6, 0.62], width=256, height=256)
    s.add_material(name="floor", textures=["", "checker"], texrepeat=[8, 8])
    floor = s.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                                 material="floor")
    floor.contype, floor.conaffinity, floor.priority = 1, 0, 1
    floor.friction = list(cfg.floor_friction)
    floor.solref = list(cfg.floor_solref)
    if cfg.floor_solimp is not None:
        floor.solimp = list(cfg.floor_solimp)
    s.worldbody.add_light(pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


def _add_feet(s: mujoco.MjSpec, bodies: dict) -> None:
    """Per side: the foot's sole box and mid-sole site, the hand site, and the Achilles closure (an equality that
    keeps tarsus = c0 - knee)."""
    for side in SIDES:
        foot = bodies[f"{side}_foot"]
        centre = _mirror_vec(_FOOT_CENTRE_FROM_TOE, side)  # relative to the foot body origin (the toe joint)
        g = foot.add_geom(name=f"{side}_foot", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(_FOOT_HALF),
                          pos=list(centre), rgba=[0.15, 0.15, 0.15, 1])
        _collide(g)
        mid = _mirror_vec(_FOOT_MID_L, side) - _mirror_vec(_JOINTS_L["toe_pitch"][1], side)
        mid[2] = centre[2] - _FOOT_HALF[2]  # exactly on the sole
        foot.add_site(name=f"{side}_foot_mid", pos=list(mid), size=[0.01, 0, 0])
        hand = _mirror_vec(_HAND_L, side) - _mirror_vec(_JOINTS_L["elbow"][1], side)
        bodies[f"{side}_forearm"].add_site(name=f"{side}_hand", pos=list(hand), size=[0.02, 0, 0])
        # tarsus = c0 - knee, as polycoef on deviations from qpos0
        eq = s.add_equality(name=f"{side}_achilles", type=mujoco.mjtEq.mjEQ_JOINT,
                            name1=f"{side}_tarsus", name2=f"{side}_knee")
        eq.data[:5] = [0.0, -1.0, 0.0, 0.0, 0.0]
        eq.solref = [0.002, 1.0]


def _add_drives_and_sensors(s: mujoco.MjSpec) -> None:
    """Foot, tarsus and shin contact pairs between the legs; one position servo per actuated joint, in motor-slot
    order; the IMU and centre-of-mass sensors."""
    for a, b in (("left_foot", "right_foot"), ("left_tarsus", "right_tarsus"), ("left_shin", "right_shin")):
        p = s.add_pair(name=f"{a}__{b}", geomname1=a, geomname2=b)
        p.condim = 3
        p.friction = [1.0, 1.0, 0.005, 0.0001, 0.0001]  # pairs do not inherit geom friction
        p.solref = [0.005, 1.0]

    for j in ACTUATED_JOINTS:  # declared in motor-slot order, so ctrl[i] is slot i
        kp, kv, flim = SERVO_GAINS[j.split("_", 1)[1]]
        act = s.add_actuator(name=j, target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-flim, flim]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE

    s.add_sensor(name="gyro", type=mujoco.mjtSensor.mjSENS_GYRO, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=IMU_SITE)
    s.add_sensor(name="accelerometer", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                 objtype=mujoco.mjtObj.mjOBJ_SITE, objname=IMU_SITE)
    s.add_sensor(name="orientation", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                 objtype=mujoco.mjtObj.mjOBJ_SITE, objname=IMU_SITE)
    s.add_sensor(name="com", type=mujoco.mjtSensor.mjSENS_SUBTREECOM, objtype=mujoco.mjtObj.mjOBJ_BODY,
                 objname=TORSO_BODY)
    s.add_sensor(name="com_vel", type=mujoco.mjtSensor.mjSENS_SUBTREELINVEL, objtype=mujoco.mjtObj.mjOBJ_BODY,
                 objname=TORSO_BODY)
    s.add_sensor(name="angmom", type=mujoco.mjtSensor.mjSENS_SUBTREEANGMOM, objtype=mujoco.mjtObj.mjOBJ_BODY,
                 objname=TORSO_BODY)


def _collide(geom) -> None:
    """Robot collision geom: touches the floor only through bitmasks."""
    geom.contype, geom.conaffinity, geom.condim = 0, 1, 3
    geom.friction = list(_CONTACT_FRICTION)
    geom.solref = [0.005, 1.0]


def _set_inertial(body, name: str, side: str) -> None:
    mass, com, (ixx, iyy, izz, ixy, ixz, iyz) = _BODIES_L[name]
    if side == "right":
        ixy, iyz = -ixy, -iyz
    body.explicitinertial = True
    body.mass = mass
    body.ipos = list(_mirror_vec(com, side))
    body.fullinertia = [ixx, iyy, izz, ixy, ixz, iyz]


def _build_chain(torso, side: str, joints, cfg: RobotConfig, bodies: dict) -> None:
    parent, parent_anchor = torso, np.zeros(3)
    for jn in joints:
        bname = _JOINT_BODY[jn]
        anchor = _leg_anchor(jn, side, cfg.leg_scale)
        body = parent.add_body(name=f"{side}_{bname}", pos=list(anchor - parent_anchor))
        _set_inertial(body, bname, side)
        axis = _mirror_vec(_JOINTS_L[jn][2], side)
        arm, damp, fric = _PASSIVE[jn]
        body.add_joint(name=f"{side}_{jn}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis / np.linalg.norm(axis)),
                       range=list(_joint_range(jn, side)), ref=nominal_qpos_joint(f"{side}_{jn}"),
                       armature=arm, damping=damp, frictionloss=fric)
        if bname in _CAPSULES_L:
            a, b, r = _CAPSULES_L[bname]
            pa = _leg_anchor(a, side, cfg.leg_scale)
            pb = _leg_anchor(b, side, cfg.leg_scale) if isinstance(b, str) else _mirror_vec(b, side)
            g = body.add_geom(name=f"{side}_{bname}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                              fromto=[*(pa - anchor), *(pb - anchor)], size=[r, 0, 0], rgba=[0.55, 0.55, 0.6, 1])
            _collide(g)
        bodies[f"{side}_{bname}"] = body
        parent, parent_anchor = body, anchor


def build_model(cfg: RobotConfig | None = None) -> mujoco.MjModel:
    """Compile the Digit-like model. Raises ``ConfigError`` on invalid options."""
    return build_spec(cfg).compile()


def export_xml(path: str | Path, cfg: RobotConfig | None = None) -> Path:
    """Write the model as MJCF (radians; compiler/option/default/asset before use, as Pinocchio's parser needs)."""
    spec = build_spec(cfg)
    spec.compile()
    return atomic_write_text(path, spec.to_xml())


# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Indices:
    """Index maps computed by name from a compiled model."""

    act_qpos: np.ndarray  # (20,) qpos index of each actuated joint, motor-slot order
    act_dof: np.ndarray  # (20,) dof index of each actuated joint
    tarsus_qpos: np.ndarray  # (2,) left, right
    knee_qpos: np.ndarray  # (2,)
    foot_sites: np.ndarray  # (2,)
    hand_sites: np.ndarray  # (2,)
    foot_geoms: np.ndarray  # (2,)
    torso: int
    imu_site: int
    floor_geom: int
    key_stand: int

    @classmethod
    def of(cls, model: mujoco.MjModel) -> Indices:
        def jid(n):
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)

        def must(kind, name):
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                raise KeyError(f"model has no {kind.name[6:].lower()} named {name!r}")
            return i

        for n in ACTUATED_JOINTS + TARSUS_JOINTS:
            must(mujoco.mjtObj.mjOBJ_JOINT, n)
        return cls(
            act_qpos=np.array([model.jnt_qposadr[jid(n)] for n in ACTUATED_JOINTS]),
            act_dof=np.array([model.jnt_dofadr[jid(n)] for n in ACTUATED_JOINTS]),
            tarsus_qpos=np.array([model.jnt_qposadr[jid(n)] for n in TARSUS_JOINTS]),
            knee_qpos=np.array([model.jnt_qposadr[jid(f"{s}_knee")] for s in SIDES]),
            foot_sites=np.array([must(mujoco.mjtObj.mjOBJ_SITE, n) for n in FOOT_SITES]),
            hand_sites=np.array([must(mujoco.mjtObj.mjOBJ_SITE, n) for n in HAND_SITES]),
            foot_geoms=np.array([must(mujoco.mjtObj.mjOBJ_GEOM, n) for n in FOOT_GEOMS]),
            torso=must(mujoco.mjtObj.mjOBJ_BODY, TORSO_BODY),
            imu_site=must(mujoco.mjtObj.mjOBJ_SITE, IMU_SITE),
            floor_geom=must(mujoco.mjtObj.mjOBJ_GEOM, "floor"),
            key_stand=must(mujoco.mjtObj.mjOBJ_KEY, KEYFRAME),
        )


def summary(model: mujoco.MjModel) -> dict:
    """Key numbers of a compiled model: nq, nv, nu, total mass [kg], nominal CoM height [m]."""
    data = mujoco.MjData(model)
    idx = Indices.of(model)
    mujoco.mj_resetDataKeyframe(model, data, idx.key_stand)
    mujoco.mj_forward(model, data)
    return {
        "nq": int(model.nq), "nv": int(model.nv), "nu": int(model.nu), "neq": int(model.neq),
        "mass_kg": float(model.body_subtreemass[idx.torso]),
        "com_height_m": float(data.subtree_com[idx.torso][2]),
        "independent_dof": int(model.nv - model.neq),
    }


# ---------------------------------------------------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    from ntp_lite.config import add_set_flag

    parser.add_argument("--variant", default="default", help="model variant (default: default)")
    parser.add_argument("--leg-scale", type=float, default=1.0, help="leg segment scale (default 1.0)")
    add_set_flag(parser)


def run(cfg: RobotConfig, out: str | Path, *, seed: int = 0, jobs: int = 1) -> dict:
    """The ``robot`` stage: the MJCF and its config under ``out/robot/<variant>-<hash of cfg>/``, and the model's
    summary. Building the robot is deterministic (``seed`` and ``jobs`` are accepted for the common signature)."""
    from ntp_lite.config import stage_dir, write_config_json

    folder = stage_dir(out, "robot", cfg.variant, cfg)
    xml = export_xml(folder / "digit.xml", cfg)
    write_config_json(folder / "config.json", robot=cfg)
    return {**summary(build_model(cfg)), "xml": str(xml)}


#: the named flags that set a field of RobotConfig (argparse dest -> field path)
CONFIG_FLAGS = {"variant": "variant", "leg_scale": "leg_scale"}


def config_from_args(args) -> RobotConfig:
    from ntp_lite.config import cli_config

    return cli_config(RobotConfig.default(), args, CONFIG_FLAGS)


def run_cli(args) -> dict:
    return run(config_from_args(args), args.out, seed=args.seed)


# ----------------------------------------------------------------------------------------------------------
# Inspection helpers (notebook 01, data card).

#: The real Agility Digit v3, for side-by-side tables.
DIGIT_FACTS = {"height_m": 1.6, "mass_kg": 45.0, "dof": 30, "actuated": 20}

#: Real Digit joint torque limit [N·m] and velocity limit [rad/s] per joint. The toe entries are the
#: toe A/B motors (41.98 N·m each), which the kit replaces by toe pitch/roll servos (≈ 80 / 24 N·m).
DIGIT_MOTORS = {
    "hip_roll": (126.68, 4.58), "hip_yaw": (79.18, 7.33), "hip_pitch": (216.93, 8.51), "knee": (231.32, 8.51),
    "toe_pitch": (41.98, 11.52), "toe_roll": (41.98, 11.52),
    "shoulder_roll": (126.68, 4.58), "shoulder_pitch": (126.68, 4.58), "shoulder_yaw": (79.18, 7.33),
    "elbow": (126.68, 4.58),
}


def joint_table(model: mujoco.MjModel):
    """One row per hinge joint of a compiled model (a ``pandas.DataFrame``), the real Digit's numbers beside.

    Columns: joint (index), motor slot (-1 = passive), child body, body mass [kg], range [deg] of the kit and
    of the real robot, nominal q [rad], kp [N·m/rad], kv [N·m·s/rad], force limit of the kit [N·m],
    torque and velocity limits of the real motor [N·m, rad/s], armature [kg·m²], damping [N·m·s/rad].
    """
    import pandas as pd

    rows = []
    for j in range(model.njnt):
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        side, base = name.split("_", 1)
        lo, hi = np.deg2rad(_JOINTS_L[base][3])
        real = (lo, hi) if side == "left" else (-hi, -lo)
        act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        body = int(model.jnt_bodyid[j])
        dof = int(model.jnt_dofadr[j])
        torque, vel = DIGIT_MOTORS.get(base, (np.nan, np.nan))
        rows.append({
            "joint": name, "slot": act, "body": mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body),
            "mass_kg": float(model.body_mass[body]),
            "range_deg": tuple(np.round(np.rad2deg(model.jnt_range[j]), 1)),
            "digit_range_deg": tuple(np.round(np.rad2deg(real), 1)),
            "q_nom_rad": float(model.qpos0[model.jnt_qposadr[j]]),
            "kp": float(model.actuator_gainprm[act, 0]) if act >= 0 else np.nan,
            "kv": float(-model.actuator_biasprm[act, 2]) if act >= 0 else np.nan,
            "force_limit_Nm": float(model.actuator_forcerange[act, 1]) if act >= 0 else np.nan,
            "digit_torque_limit_Nm": torque, "digit_velocity_limit_rad_s": vel,
            "armature": float(model.dof_armature[dof]), "damping": float(model.dof_damping[dof]),
        })
    return pd.DataFrame(rows).set_index("joint")


def digit_comparison(model: mujoco.MjModel):
    """Whole-robot numbers of the kit model next to the real Digit's (a ``pandas.DataFrame``).

    Height is the top of the head at the keyframe [m]; DoF counts the free base (6) plus independent joints.
    """
    import pandas as pd

    data = mujoco.MjData(model)
    idx = Indices.of(model)
    mujoco.mj_resetDataKeyframe(model, data, idx.key_stand)
    mujoco.mj_forward(model, data)
    def half_height(g):  # upright, world-aligned torso geoms: a box or a vertical cylinder
        return model.geom_size[g][1 if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER else 2]

    torso_geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == idx.torso]
    top = max(data.geom_xpos[g][2] + half_height(g) for g in torso_geoms)
    kit = {"height_m": float(top), "mass_kg": float(model.body_subtreemass[idx.torso]),
           "dof": int(model.nv - model.neq), "actuated": int(model.nu)}
    return pd.DataFrame({"digit": DIGIT_FACTS, "kit": kit})
