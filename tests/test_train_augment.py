"""Training-time image augmentation: the geometry of the crop, the jitter's ranges, wrist cameras left
in place, the training loss reached, and a resumed run augmenting as the uninterrupted one did."""

import math

import pytest
import torch
from test_train_loop import _cfg, _data, _weights

from traj2action import constants as C
from traj2action.config import ConfigError
from traj2action.train.augment import augment_batch, augment_images, color_jitter, crop_and_rotate
from traj2action.train.config import TRAIN_PRESETS, AugmentConfig
from traj2action.train.trainer import train


def _ramp(b=4, size=32):
    """(B, 3, S, S) in [0, 1], rising left to right: pixel centres at (j + 0.5) / S."""
    row = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    return row.expand(b, 3, size, size).clone()


def test_a_full_unturned_crop_is_the_image_itself():
    x = torch.rand(3, 3, 16, 16)
    assert torch.allclose(crop_and_rotate(x, 1.0, 0.0), x, atol=1e-5)


def test_a_crop_zooms_in_by_its_scale_and_stays_inside_the_image():
    torch.manual_seed(0)
    x = _ramp()
    out = crop_and_rotate(x, 0.5, 0.0)
    slope = out[..., 1:] - out[..., :-1]  # one pixel apart: 1 / S in the input, s / S in a crop of scale s
    assert torch.allclose(slope, torch.full_like(slope, 0.5 / 32), atol=1e-5)
    assert out.min() >= 0.0 and out.max() <= 1.0  # nothing from outside the image came in
    assert len({round(float(v), 4) for v in out[:, 0, 0, 0]}) > 1  # each row its own crop


def test_a_turn_keeps_the_centre_and_stays_within_its_angle():
    torch.manual_seed(0)
    x = torch.ones(8, 3, 33, 33)
    out = crop_and_rotate(x, 1.0, 5.0)
    assert torch.allclose(out[..., 16, 16], torch.ones(8, 3))
    # a corner turned by at most 5 degrees moves at most |corner| * 2 sin(2.5 deg) ~ 0.06 in [-1, 1]
    # units: ~1 pixel; a 45-degree turn would black out far more of the border
    black = (out[:, 0] < 0.5).float().mean()
    assert 0.0 < black < 0.05
    assert (crop_and_rotate(x, 1.0, 45.0)[:, 0] < 0.5).float().mean() > 0.1
    assert math.isfinite(float(out.sum()))


def test_the_colour_jitter_stays_in_its_ranges():
    torch.manual_seed(0)
    grey = torch.full((64, 3, 4, 4), 0.5)
    bright = color_jitter(grey, 0.3, 0.0, 0.0)
    ratio = bright[:, 0, 0, 0] / 0.5
    assert ratio.min() >= 0.7 - 1e-6 and ratio.max() <= 1.3 + 1e-6 and ratio.std() > 0.05
    # a grey image has no contrast and no colour to change
    assert torch.allclose(color_jitter(grey, 0.0, 0.4, 0.5), grey, atol=1e-6)
    colour = torch.rand(64, 3, 4, 4)
    out = color_jitter(colour, 0.3, 0.4, 0.5)
    assert out.min() >= 0.0 and out.max() <= 1.0 and not torch.allclose(out, colour)
    assert torch.equal(color_jitter(colour, 0.0, 0.0, 0.0), colour)


def test_a_batch_is_augmented_per_camera_and_nothing_else_changes():
    torch.manual_seed(0)
    left, ego = _ramp() * 2 - 1, _ramp() * 2 - 1
    state = torch.randn(4, 8)
    batch = {C.IMAGE_LEFT: left, C.IMAGE_EGO: ego, C.STATE: state, C.TASK: ["pick"] * 4}
    geometric_only = AugmentConfig(enabled=True, brightness=0.0, contrast=0.0, saturation=0.0)
    out = augment_batch(batch, geometric_only)
    assert out[C.STATE] is state and out[C.TASK] is batch[C.TASK]
    assert torch.allclose(out[C.IMAGE_EGO], ego, atol=1e-6)  # a wrist camera is not cropped or turned
    assert not torch.allclose(out[C.IMAGE_LEFT], left, atol=1e-3)
    assert out[C.IMAGE_LEFT].shape == left.shape and out[C.IMAGE_LEFT].dtype == left.dtype
    assert out[C.IMAGE_LEFT].min() >= -1.0 and out[C.IMAGE_LEFT].max() <= 1.0
    half = augment_images(left.to(torch.bfloat16), geometric_only)
    assert half.dtype == torch.bfloat16


def test_pi0_trains_with_pi0s_augmentation_and_the_simulation_presets_without():
    assert TRAIN_PRESETS["pi0"].augment == AugmentConfig(enabled=True)
    assert all(not TRAIN_PRESETS[p].augment.enabled for p in ("sim", "sim-state", "tiny"))
    pi0 = AugmentConfig()
    assert (pi0.crop_scale, pi0.rotate_deg, pi0.brightness, pi0.contrast, pi0.saturation) == (
        0.95,
        5.0,
        0.3,
        0.4,
        0.5,
    )


@pytest.mark.parametrize(
    "bad, match",
    [
        ("augment.crop_scale=0", "crop_scale"),
        ("augment.rotate_deg=-1", "rotate_deg"),
        ("augment.contrast=2", "contrast"),
    ],
)
def test_bad_augmentation_settings_are_refused(bad, match):
    with pytest.raises(ConfigError, match=match):
        _cfg(bad).validate()


def test_augmented_training_reaches_the_loss_and_resumes_exactly(tmp_path):
    on = ("augment.enabled=true",)
    train(_cfg("steps=1"), tmp_path / "plain", _data(), progress=False)
    straight = train(_cfg(*on), tmp_path / "a", _data(), progress=False)
    assert straight.step == 3
    plain, first = _weights(tmp_path / "plain", 1), _weights(tmp_path / "a", 1)
    assert any(not torch.equal(plain[k], first[k]) for k in plain)  # the augmented images were trained on
    train(_cfg(*on, "steps=2"), tmp_path / "b", _data(), progress=False)
    train(_cfg(*on), tmp_path / "b", _data(), progress=False)
    a, b = _weights(tmp_path / "a", 3), _weights(tmp_path / "b", 3)
    assert all(torch.equal(a[k], b[k]) for k in a)
