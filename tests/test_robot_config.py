import pytest

from traj2action.config import ConfigError
from traj2action.robot.config import CONFIG_DIR, DeviceConfig, load_device_config


def test_shipped_examples_load():
    assert load_device_config(CONFIG_DIR / "human_rig_example.json").cameras[3].backend == "opencv"
    sim = load_device_config(CONFIG_DIR / "sim.json")
    assert sim.robot == "sim" and sim.teleop == "scripted"
    franka = load_device_config(CONFIG_DIR / "franka_example.json")
    assert [c.name for c in franka.cameras] == ["left", "ego"] and franka.cameras[0].backend == "realsense"
    assert franka.safety.max_translation_m == 0.01 and franka.safety.workspace_low == (0.25, -0.4, 0.02)


def test_toml_config(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(
        'robot = "kinematic"\ncontrol_hz = 15\n[safety]\nmax_rotation_rad = 0.05\n'
        '[[cameras]]\nname = "left"\ndevice = "/dev/video2"\n'
    )
    cfg = load_device_config(path)
    assert isinstance(cfg, DeviceConfig) and cfg.control_hz == 15.0
    assert cfg.safety.max_rotation_rad == 0.05 and cfg.cameras[0].device == "/dev/video2"


@pytest.mark.parametrize(
    "text, words",
    [
        ("{not json", "not valid json"),
        ('{"robto": "sim"}', "unknown fields ['robto']"),
        ('{"robot": "ur5"}', "ur5"),
        ('{"safety": {"max_translation_m": "fast"}}', "max_translation_m"),
        ('{"robot": "franka", "cameras": [{"name": "left"}]}', "needs cameras named"),
        ('{"cameras": [{"name": "left"}, {"name": "left"}]}', "duplicate"),
    ],
)
def test_bad_configs_name_file_and_field(tmp_path, text, words):
    path = tmp_path / "dev.json"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_device_config(path)
    assert str(path) in str(e.value) and words in str(e.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="examples"):
        load_device_config(tmp_path / "nope.json")
