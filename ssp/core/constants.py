"""The prediction protocol (ETH/UCY, Social GAN's split) and the scene classes: defined once here.

Every model, the data loaders, the evaluation and the service use these; a manifest records
``obs_steps``, ``pred_steps`` and ``step_s`` of the model it describes.
"""

from __future__ import annotations

#: Seconds between two steps of a track (2.5 fps).
STEP_S = 0.4
#: Observed steps per agent (3.2 s); the last one (index 7) is "now".
OBS_STEPS = 8
#: Predicted steps per agent (4.8 s).
PRED_STEPS = 12
#: Steps of one protocol window.
SEQ_LEN = OBS_STEPS + PRED_STEPS

#: The semantic scene classes, in the channel order of every ``[5, H, W]`` scene mask.
CLASSES: tuple[str, ...] = ("walkable", "vegetation", "drivable", "non_drivable", "sidewalk")
N_CLASSES = len(CLASSES)
