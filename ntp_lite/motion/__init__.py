"""Human motion sources, all yielding one type: :class:`MotionClip` (named keypoints [m], world frame, z up).

* :func:`load_deepmimic`: the real DeepMimic walk / run clips shipped in ``pybullet_data`` (one stride each), with
  forward kinematics of their skeleton, per-clip grounding and loop tiling.
* :func:`synthesize_gait`: a contact-consistent synthetic gait generator (normative sagittal joint-angle curves
  by speed, anthropometrics, stance foot pinned to the ground): forward, backward, turning, side-stepping,
  standing and running. The embedded default that gives the volume.
* :func:`load_bvh`, :func:`load_amass`, :func:`load_phalp`: users' own files. PHALP files are pickles and load
  only with ``trusted=True``. Malformed files raise :class:`MotionError` naming the file and the field.
* :func:`emulate_video`: a video-reconstruction noise emulator applied to clean keypoints.

Frame convention of every clip: right-handed, z up, metres; x is the initial walking direction where known.
"""

# one module per source (deepmimic, synthetic, bvh, amass, phalp, video) over the clip type (clip), each registering
# itself in the source registry (sources) when imported: a new source is one module + one import line here. This
# package re-exports their API
from ntp_lite.motion.amass import (  # noqa: F401
    SMPL_PARENTS,
    SMPL_TO_KP,
    load_amass,
    smpl_fk,
)
from ntp_lite.motion.bvh import (  # noqa: F401
    BVH_UNITS,
    load_bvh,
)
from ntp_lite.motion.clip import (  # noqa: F401
    GRAVITY,
    KEYPOINTS,
    KP,
    LOADER_VERSION,
    LR_PAIRS,
    MotionClip,
    MotionError,
    canonicalize,
    estimate_contact,
    heading_of,
    mpjpe,
    repair_lr_swaps,
    resample,
)
from ntp_lite.motion.deepmimic import (  # noqa: F401
    DEEPMIMIC_CLIPS,
    DEEPMIMIC_LICENCE,
    deepmimic_path,
    load_deepmimic,
)
from ntp_lite.motion.phalp import (  # noqa: F401
    OP25,
    load_phalp,
)
from ntp_lite.motion.sources import (  # noqa: F401
    SOURCES,
    ClipRequest,
    MotionSource,
    clip_for,
    get_source,
    register,
)
from ntp_lite.motion.synthetic import (  # noqa: F401
    GAIT_KINDS,
    SCHWARTZ_REFERENCE,
    GaitConfig,
    gait_clip,
    normative_angles,
    synthesize_gait,
)
from ntp_lite.motion.video import (  # noqa: F401
    VideoNoiseConfig,
    emulate_video,
)
