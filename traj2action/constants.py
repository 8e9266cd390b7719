"""Names and sizes shared by every part of the package (docs/architecture.md).

Quaternions are stored in ``xyzw`` order everywhere (state, environment state, geometry helpers).
"""

from typing import Literal, get_args

# Feature keys of the on-disk datasets (LeRobot naming).
IMAGE_PREFIX = "observation.images."
CAMERAS = ("left", "ego")
IMAGE_LEFT = "observation.images.left"
IMAGE_EGO = "observation.images.ego"
STATE = "observation.state"
TRAJECTORY_STATE = "observation.trajectory_state"
ENVIRONMENT_STATE = "observation.environment_state"
BODY_POSE_DIM = 7  # environment state per task body: position relative to the endpoint (3), quat xyzw (4)
ACTION = "action"
HAND_KEYPOINTS_3D = "observation.hand.keypoints_3d"

# Keys the loader adds to each training sample.
TRAJECTORY = "trajectory"
ACTION_IS_PAD = "action_is_pad"
TRAJECTORY_IS_PAD = "trajectory_is_pad"
# Stats of each chunk step's trajectory point less the current endpoint, (H, 3) flattened (the
# ``endpoint_step`` trajectory frame).
TRAJECTORY_OFFSET = "trajectory_offset"
HAS_ACTION = "has_action"
TASK = "task"
# Real-time chunking: what a request carries about the previous chunk (ours; a stock openpi server ignores
# them). The previous chunk from the new chunk's first step on, (L, 7) and its plan (L, 3), and the number
# of its first steps already committed (they execute while the new chunk is computed).
RTC_ACTION_PREFIX = "rtc.action_prefix"
RTC_TRAJECTORY_PREFIX = "rtc.trajectory_prefix"
RTC_DELAY = "rtc.delay"
# The prompt as token ids and their mask (LeRobot's names), added by ``Traj2ActionPolicy.with_tokens``.
LANGUAGE_TOKENS = "observation.language.tokens"
LANGUAGE_MASK = "observation.language.attention_mask"
IMAGE_MASK_PREFIX = "observation.image_masks."

# The features the model reads are metres, radians, gripper widths and commands: a value beyond this is a
# damaged file or a broken client (a 1e30 action trained silently; a 1e38 state gave NaN actions), never a
# real measurement. Datasets and the policy server refuse it.
MAX_PHYSICAL = 1e4

# Hand keypoints, MANO-21 order (docs/hand.md): 0 wrist, 16 thumb tip, 17 index tip. The hand's endpoint
# (docs/hand.md) is the midpoint of those two tips: ``geometry.hand_endpoint``.
NUM_HAND_KEYPOINTS = 21
THUMB_TIP, INDEX_TIP = 16, 17
# Fixed evaluation (and validation) configurations per simulated task.
NUM_EVAL_CONFIGS = 50

# The model variants (docs/model.md); what each one is: ModelConfig.has_trajectory_expert and friends.
Variant = Literal["baseline", "traj2action", "naive_cotrain", "shared_expert"]
VARIANTS: tuple[str, ...] = get_args(Variant)

# Dimensions.
STATE_DIM = 8  # xyz (3) + quaternion xyzw (4) + gripper width (1)
# The state quaternion's sign: the hemisphere of the gripper pointing down (fingers closing along world x),
# so it is continuous over every pose less than 180 degrees from it. With the usual w >= 0 instead, a
# down-pointing gripper (w ~ 0) flips between q and -q within an episode, a jump of ~1.4 in the state.
STATE_QUAT_REFERENCE = (0.5**0.5, 0.5**0.5, 0.0, 0.0)
TRAJECTORY_DIM = 3  # endpoint xyz
ACTION_DIM = 7  # dpos (3) + axis-angle drot (3) + gripper command in [-1, 1] (+1 close)
CHUNK = 50
MAX_DIM = 32

EMBODIMENTS = ("robot", "human")
TASKS = ("pwb", "ptt", "srp", "spc")
# What the action expert acts on in an evaluation (traj2action.eval.plans): its own plan, noise, the operator's.
PLANS = ("own", "noise", "oracle")

# Gripper hysteresis thresholds used when executing a command (docs/architecture.md).
GRIPPER_CLOSE_ABOVE = 0.95
GRIPPER_OPEN_BELOW = -0.95
