"""2D hand keypoints per camera: MediaPipe's HandLandmarker (Tasks API, optional ``traj2action[hand]``)
behind a small protocol, so tests and simulated sessions can use other sources.

A detector sees one camera's frames in time order and returns, per frame, a (21, 3) float array
``[u, v, confidence]`` in pixels and MediaPipe landmark order, or None when the hand is not found.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from traj2action.config import frozen

NUM_LANDMARKS = 21


class HandDetector(Protocol):
    def detect(self, image: np.ndarray, timestamp_ms: int) -> np.ndarray | None:
        """RGB uint8 (H, W, 3) -> (21, 3) [u, v, confidence] or None."""


@frozen
class DetectorConfig:
    """MediaPipe HandLandmarker settings. ``model_path`` is the ``hand_landmarker.task`` bundle the user
    supplies (nothing is downloaded). MediaPipe labels handedness as if the image were mirrored (a selfie
    camera); ``mirrored=False`` (static cameras) flips its label to the real hand."""

    model_path: str = "models/hand_landmarker.task"
    num_hands: int = 2
    min_detection_confidence: float = 0.5
    min_presence_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    mirrored: bool = False


def pick_hand(
    hands: list[tuple[str, float, np.ndarray]], want: str, mirrored: bool
) -> tuple[float, np.ndarray] | None:
    """Among (handedness label, score, (21, 2) pixels), the most confident hand that is ``want``
    ('left' / 'right') once MediaPipe's mirrored labelling is undone; None if there is none."""
    flip = {"left": "right", "right": "left"}
    best = None
    for label, score, uv in hands:
        real = label.lower() if mirrored else flip.get(label.lower(), label.lower())
        if real == want and (best is None or score > best[0]):
            best = (score, uv)
    return best


class MediaPipeDetector:
    """One HandLandmarker in VIDEO mode (it tracks across frames) for one camera."""

    def __init__(self, config: DetectorConfig, hand: str = "right"):
        path = Path(config.model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"MediaPipe hand landmarker model not found at {path}: download hand_landmarker.task from "
                "MediaPipe's hand landmarker page and pass --landmarker PATH (it is never downloaded for you)"
            )
        try:
            import mediapipe as mp
            from mediapipe.tasks.python import BaseOptions
            from mediapipe.tasks.python.vision import HandLandmarker, HandLandmarkerOptions, RunningMode
        except ImportError as e:
            raise ImportError("MediaPipe is not installed: pip install 'traj2action[hand]'") from e
        self._mp = mp
        self.config, self.hand = config, hand
        options = HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(path)),
            running_mode=RunningMode.VIDEO,
            num_hands=config.num_hands,
            min_hand_detection_confidence=config.min_detection_confidence,
            min_hand_presence_confidence=config.min_presence_confidence,
            min_tracking_confidence=config.min_tracking_confidence,
        )
        self._landmarker = HandLandmarker.create_from_options(options)

    def detect(self, image: np.ndarray, timestamp_ms: int) -> np.ndarray | None:
        h, w = image.shape[:2]
        frame = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(image))
        result = self._landmarker.detect_for_video(frame, int(timestamp_ms))
        hands = []
        for lms, handed in zip(result.hand_landmarks, result.handedness, strict=True):
            uv = np.array([[lm.x * w, lm.y * h] for lm in lms], dtype=np.float64)
            hands.append((handed[0].category_name, float(handed[0].score), uv))
        best = pick_hand(hands, self.hand, self.config.mirrored)
        if best is None:
            return None
        score, uv = best
        return np.column_stack([uv, np.full(NUM_LANDMARKS, score)])

    def close(self) -> None:
        self._landmarker.close()
