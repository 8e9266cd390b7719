"""``traj2action diagnose``: does the action expert follow its plan? Figures, nulls, bad input, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from traj2action import constants as C
from traj2action.cli.main import main
from traj2action.config import override
from traj2action.data.synthetic import write_synthetic
from traj2action.eval import diagnose as dg
from traj2action.model import MODEL_PRESETS, build_policy, save_pretrained, unit_stats
from traj2action.model.policy import Traj2ActionPolicy

TINY = MODEL_PRESETS["tiny"]
SMALL = dg.DiagnoseConfig(samples=8, batch_size=4, plot_samples=2)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on a shared CPU a second OpenMP thread mostly spins (docs/training.md)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Training data, held-out robot data (actions at the trajectory's 10 fps) and a trained tiny run."""
    root = tmp_path_factory.mktemp("diagnose")
    kw = dict(episodes=2, length=24, image_size=32, environment_state_dim=6, fps=10)
    robot = write_synthetic(root / "robot", "robot", **kw)
    held_out = write_synthetic(root / "robot_heldout", "robot", **kw, seed=5)
    human = write_synthetic(root / "human", "human", episodes=2, length=30, image_size=32, seed=1)
    args = ["train", "--preset", "tiny", "--robot", str(robot), "--human", str(human)]
    assert main([*args, "--out", str(root / "run"), "--steps", "2", "--no-progress"]) == 0
    return {"root": root, "robot": robot, "held_out": held_out, "human": human, "run": root / "run"}


def _policy(variant="traj2action", seed=0, cls=Traj2ActionPolicy, **kw):
    cfg = override(TINY, [f"variant={variant}"])
    torch.manual_seed(seed)
    policy = cls(cfg, unit_stats(cfg), **kw)
    return policy.eval()


class CoupledStub(Traj2ActionPolicy):
    """The tiny policy with a hand-built velocity: the action velocity reads x_traj with weight
    ``coupling`` (0: not at all) and nothing else of the input; sampling goes through it too."""

    def __init__(self, cfg, stats, coupling=0.0):
        super().__init__(cfg, stats)
        self.coupling = coupling

    def velocity(self, obs, x_act, x_traj, t, drop_prefix=None, has_action=None):
        v_act = 0.5 * x_act + self.coupling * x_traj[..., :1].expand_as(x_act)
        return v_act, 0.3 * x_traj

    def sample(self, observation, noise=None, num_steps=None, autocast_dtype=None, use_cache=True):
        return super().sample(observation, noise, num_steps, autocast_dtype, use_cache=False)


class Same(torch.utils.data.Dataset):
    """``n`` copies of one sample: every swap is a swap with itself."""

    def __init__(self, base, i, n=6):
        self.sample, self.n = base[i], n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return self.sample


def _noise(cfg, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed flow noise for ``n`` samples: (n, H, max_action_dim), (n, H, max_trajectory_dim)."""
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(n, cfg.chunk, cfg.max_action_dim, generator=g),
        torch.randn(n, cfg.chunk, cfg.max_trajectory_dim, generator=g),
    )


def _samples(data, policy, *keys):
    return dg.open_samples([data[k] for k in keys], policy.cfg)


def test_own_euler_loop_in_plan_mode_is_sample(data):
    from traj2action.eval.evaluate import load_policy
    from traj2action.train.checkpoint import resolve_checkpoint

    policy = load_policy(resolve_checkpoint(data["run"])).eval()
    samples = _samples(data, policy, "held_out")
    batch = torch.utils.data.default_collate([samples[i] for i in range(0, 12, 3)])
    na, nt = _noise(policy.cfg, 4)
    ref = policy.sample(batch, noise={"action": na, "trajectory": nt})
    own = dg.sample_with_trajectory(policy, batch, na, nt, "plan")
    torch.testing.assert_close(own["action"], ref["action"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(own["trajectory"], ref["trajectory"], atol=1e-4, rtol=1e-4)
    # ground truth and noise tokens give other actions (the trained tiny model reads its T block)
    _, traj = dg.normalised_targets(policy, batch)
    gt = dg.sample_with_trajectory(policy, batch, na, nt, "ground_truth", traj)
    pure = dg.sample_with_trajectory(policy, batch, na, nt, "noise")
    assert "trajectory" not in gt and gt["action"].shape == (4, TINY.chunk, 7)
    assert not torch.equal(gt["action"], pure["action"])
    with pytest.raises(ValueError, match="needs the normalised trajectory"):
        dg.sample_with_trajectory(policy, batch, na, nt, "ground_truth")


def test_teacher_forcing_changes_only_when_actions_read_the_plan(data):
    results = {}
    for coupling in (0.0, 1.0):
        policy = _policy(cls=CoupledStub, coupling=coupling)
        samples = _samples(data, policy, "held_out")
        results[coupling] = dg.diagnose(policy, samples, SMALL)
    for coupling, rep in results.items():
        tf = rep["teacher_forcing"]["prefix_kept"]
        mse = {m: tf[m]["action_mse"] for m in dg.TRAJECTORY_MODES}
        assert all(v is not None and np.isfinite(v) for v in mse.values()), mse
        assert tf["plan"]["samples"] == 8
        if coupling == 0:  # same noise, a velocity blind to x_traj: identical chunks in every mode
            assert mse["plan"] == mse["ground_truth"] == mse["noise"]
            sens = rep["plan_sensitivity"]["by_time"][1]["prefix_kept"]
            assert sens["rms_dv_trajectory_swap"] == 0.0
        else:
            assert abs(mse["ground_truth"] - mse["noise"]) > 1e-3 * mse["noise"]
            assert abs(mse["plan"] - mse["noise"]) > 1e-3 * mse["noise"]
            sens = rep["plan_sensitivity"]["by_time"][1]["prefix_kept"]
            assert sens["rms_dv_trajectory_swap"] > 0
            # the stub ignores the observation: nothing to compare with, so no ratio
            assert sens["rms_dv_observation_swap"] == 0.0 and sens["ratio"] is None


def test_swapping_identical_samples_gives_zero_sensitivity(data):
    policy = _policy()
    base = _samples(data, policy, "held_out")
    rep = dg.diagnose(policy, Same(base, 3), dg.DiagnoseConfig(samples=6, batch_size=6))
    assert rep["samples"] == {"robot": 6, "human": 0}
    rows = rep["plan_sensitivity"]["by_time"]
    assert [r["t"] for r in rows] == [0.9, 0.5, 0.2]
    for row in rows:
        for prefix in dg.PREFIX_MODES:
            s = row[prefix]
            assert s["rms_dv_trajectory_swap"] == 0.0 and s["rms_dv_observation_swap"] == 0.0
            assert (
                s["velocity_mse"] == s["velocity_mse_trajectory_swap"] == s["velocity_mse_observation_swap"]
            )
            assert s["rms_velocity"] > 0
    # distinct samples: both swaps move the velocity of the random-weight model
    batch = torch.utils.data.default_collate([base[i] for i in (0, 9, 17, 30)])
    na, nt = _noise(policy.cfg, 1)
    with torch.no_grad():
        s = dg.sensitivity(policy, batch, 0.5, na, nt)
    assert (s["dv_observation_ms"] > 0).all() and (s["dv_trajectory_ms"] > 0).all()


class ReadsOneStatePart(Traj2ActionPolicy):
    """The tiny policy whose action velocity reads one environment-state slice and nothing else of the
    observation (the trajectory velocity reads none of it)."""

    def __init__(self, cfg, stats, dims=slice(3, 7)):
        super().__init__(cfg, stats)
        self.dims = dims

    def velocity(self, obs, x_act, x_traj, t, drop_prefix=None, has_action=None):
        env = torch.as_tensor(obs[C.ENVIRONMENT_STATE])[:, self.dims].sum(-1)
        return 0.5 * x_act + env[:, None, None], None if x_traj is None else 0.3 * x_traj


@pytest.mark.parametrize("variant", ["traj2action", "baseline"])
def test_state_sensitivity_names_the_part_the_actions_read(tmp_path, variant):
    """A shortcut shows: the action velocity moves with body 0's orientation alone (share 1), with no other
    part (share 0); the trajectory velocity with none."""
    bodies = ("tomato", "tray")
    robot = write_synthetic(
        tmp_path / "robot", "robot", episodes=2, length=24, image_size=32, environment_state_dim=14, fps=10
    )
    cfg = override(TINY, [f"variant={variant}", "environment_state_dim=14"])
    torch.manual_seed(0)
    policy = ReadsOneStatePart(cfg, unit_stats(cfg)).eval()
    rep = dg.diagnose(policy, dg.open_samples([robot], cfg), SMALL, body_names=bodies)
    ss = rep["environment_state_sensitivity"]
    assert ss["t"] == 0.5 and [b["body"] for b in ss["bodies"]] == list(bodies)
    outputs = ["action", "trajectory"] if variant == "traj2action" else ["action"]
    assert set(ss["whole"]) == set(outputs) and ss["whole"]["action"] > 0
    shares = {(b["body"], part): b[part]["action"]["share"] for b in ss["bodies"] for part in dg.STATE_PARTS}
    assert shares.pop(("tomato", "orientation")) == pytest.approx(1.0)
    assert all(v == 0.0 for v in shares.values())
    if variant == "traj2action":
        assert ss["whole"]["trajectory"] == 0.0
    assert "tomato orientation 100%" in " ".join(rep["summary"]["reading"])
    # without names (or a count that does not match), bodies are numbered
    rep = dg.diagnose(policy, dg.open_samples([robot], cfg), SMALL, body_names=("one",))
    assert [b["body"] for b in rep["environment_state_sensitivity"]["bodies"]] == ["body 0", "body 1"]


def test_report_keys_shapes_and_plan_figures(data):
    policy = _policy()
    samples = _samples(data, policy, "held_out", "human")
    rep = dg.diagnose(policy, samples, SMALL)
    assert rep["samples"] == {"robot": 8, "human": 8}
    assert set(rep) >= {"teacher_forcing", "plan_quality", "plan_sensitivity", "summary", "null_reasons"}
    tf = rep["teacher_forcing"]
    for prefix in dg.PREFIX_MODES:
        for mode in dg.TRAJECTORY_MODES:
            g = tf[prefix][mode]
            names = ("action_mse", "ee_path_error_cm", "ee_final_error_cm")
            assert set(g) == {"samples", *names, *(f"{k}_sem" for k in names)}
            assert g["action_mse"] > 0 and g["ee_final_error_cm"] >= 0
    pq = rep["plan_quality"]
    for kind in ("robot", "human"):
        assert pq[kind]["samples"] > 0 and pq[kind]["ade_cm"] > 0 and pq[kind]["fde_cm"] > 0
        assert pq[kind]["plan_jitter_cm"] > pq[kind]["ground_truth_jitter_cm"]  # an untrained plan is jagged
    # the data's own actions add up to its trajectory (actions at the trajectory's clock)
    assert pq["plan_action_agreement"]["ground_truth_vs_true_actions_cm"] < 1e-2
    assert pq["plan_action_agreement"]["plan_vs_sampled_actions_cm"] > 0.1
    assert rep["summary"]["follows_plan"] in (True, False)
    assert set(rep["null_reasons"]) == {"endpoint_feedback"}  # the fixture's 6-dim state is no sim layout
    kinds = [e["embodiment"] for e in rep["examples"]]
    assert kinds == ["robot", "robot", "human", "human"]
    assert np.asarray(rep["examples"][-1]["plan"]).shape == (TINY.chunk, 3)
    json.dumps(rep)  # JSON-ready
    # same seed, same figures; another seed, other frames
    again = dg.diagnose(policy, samples, SMALL)
    assert again["teacher_forcing"] == tf
    idx = dg.select_indices(samples, SMALL)
    other = dg.select_indices(samples, dg.DiagnoseConfig(samples=8, seed=1))
    assert not np.array_equal(idx["robot"], other["robot"])
    assert not samples.is_human[idx["robot"]].any() and samples.is_human[idx["human"]].all()


def test_plan_errors_by_hand():
    true = torch.zeros(1, 4, 3)
    true[0, :, 0] = torch.tensor([0.0, 0.01, 0.02, 0.02])
    plan = true.clone()
    plan[0, 1, 1] = 0.03  # a 3 cm kink at step 1
    pad = torch.tensor([[False, False, False, True]])
    e = dg.plan_errors(plan, true, pad)
    assert e["ade_cm"].item() == pytest.approx(1.0, abs=1e-4)  # (0 + 3 + 0) / 3 real steps
    assert e["fde_cm"].item() == pytest.approx(0.0, abs=1e-5)
    assert e["start_cm"].item() == pytest.approx(0.0, abs=1e-5)
    assert e["offset_cm"].item() == pytest.approx(1.0, abs=1e-4)  # the kink's 3 cm over 3 real steps
    # once that 1 cm offset is removed: |(0, -1)|, |(0, 2)|, |(0, -1)| cm -> 4 / 3
    assert e["shape_cm"].item() == pytest.approx(4 / 3, abs=1e-4)
    shifted = dg.plan_errors(true + torch.tensor([0.0, 0.0, 0.02]), true, pad)  # right shape, 2 cm too high
    assert shifted["start_cm"].item() == pytest.approx(2.0, abs=1e-4)
    assert shifted["offset_cm"].item() == pytest.approx(2.0, abs=1e-4)
    assert shifted["shape_cm"].item() == pytest.approx(0.0, abs=1e-4)
    signed = [shifted[f"offset_{a}_cm"].item() for a in "xyz"]
    assert signed == pytest.approx([0.0, 0.0, 2.0], abs=1e-4)  # which way: up
    assert dg.plan_errors(true - 0.02, true, pad)["offset_x_cm"].item() == pytest.approx(-2.0, abs=1e-4)
    assert e["plan_jitter_cm"].item() == pytest.approx(6.0, abs=1e-4)  # |0 - 2*3 + 0| over one real d2
    assert e["ground_truth_jitter_cm"].item() == pytest.approx(0.0, abs=1e-4)
    first = dg.plan_errors(plan, true, pad, executed=2)  # steps 0-1: the kink is horizontal (y)
    assert first["executed_ade_cm"].item() == pytest.approx(1.5, abs=1e-4)
    assert first["executed_horizontal_cm"].item() == pytest.approx(1.5, abs=1e-4)
    assert shifted["ade_cm"].item() == pytest.approx(2.0, abs=1e-4) and "executed_ade_cm" not in shifted
    high = dg.plan_errors(true + torch.tensor([0.0, 0.0, 0.02]), true, pad, executed=2)
    assert high["executed_horizontal_cm"].item() == pytest.approx(0.0, abs=1e-4)  # 2 cm high: none sideways
    all_pad = dg.plan_errors(plan, true, torch.ones(1, 4, dtype=torch.bool), executed=2)
    assert all(torch.isnan(v).all() for v in all_pad.values())


def test_a_chunk_phase_is_read_from_its_gripper_commands():
    action = torch.zeros(4, 6, 7)
    action[..., 6] = -1.0  # open throughout: approach
    action[1, 2:, 6] = 1.0  # closes at step 2, inside a 3-step window: grasp
    action[2, :, 6] = 1.0  # closed from the first step: hold
    action[3, 4:, 6] = 1.0  # closes at step 4, after the window: still approach
    assert dg.chunk_phase(action, 3).tolist() == [0, 1, 2, 0]
    assert dg.chunk_phase(action, 6).tolist() == [0, 1, 2, 1]
    action[0, 1, 6] = C.GRIPPER_CLOSE_ABOVE  # at the threshold: not yet closed
    assert dg.chunk_phase(action, 6)[0] == 0


def test_the_phases_split_the_action_errors_without_losing_a_frame(data):
    policy = _policy()
    rep = dg.diagnose(policy, _samples(data, policy, "held_out"), SMALL)
    tf, by_phase = rep["teacher_forcing"], rep["teacher_forcing"]["by_phase"]
    for mode in dg.TRAJECTORY_MODES:
        parts = [by_phase[k][mode] for k in dg.PHASES]
        assert sum(p["samples"] for p in parts) == tf["prefix_kept"][mode]["samples"] == 8
        weighted = sum(p["action_mse"] * p["samples"] for p in parts if p["samples"]) / 8
        assert weighted == pytest.approx(tf["prefix_kept"][mode]["action_mse"], rel=1e-4)
    assert set(rep["summary"]["action_mse_plan_by_phase"]) == set(dg.PHASES)
    with pytest.raises(ValueError, match="grasp_window_s must be > 0"):
        dg.diagnose(policy, _samples(data, policy, "held_out"), dg.DiagnoseConfig(grasp_window_s=0))


def test_baseline_checkpoint_gives_nulls_with_reasons(data, tmp_path):
    policy = _policy("baseline")
    save_pretrained(policy, tmp_path / "baseline")  # a bare pretrained folder is a checkpoint too
    out = tmp_path / "out"
    rep = dg.diagnose_checkpoint(tmp_path / "baseline", [data["held_out"], data["human"]], out, SMALL)
    assert rep["variant"] == "baseline" and not rep["has_trajectory_expert"]
    assert rep["teacher_forcing"]["prefix_kept"]["plan"]["action_mse"] > 0
    assert rep["teacher_forcing"]["prefix_kept"]["ground_truth"] is None
    assert rep["teacher_forcing"]["prefix_kept"]["noise"] is None
    assert all(v is None for v in rep["teacher_forcing"]["prefix_dropped"].values())
    assert rep["plan_quality"] is None and rep["plan_sensitivity"] is None
    assert all(rep["teacher_forcing"]["by_phase"][k]["noise"] is None for k in dg.PHASES)
    assert rep["samples"] == {"robot": 8, "human": 0}
    reasons = rep["null_reasons"]
    for key in ("plan_quality", "plan_sensitivity", "teacher_forcing.prefix_kept.noise", "closed_loop"):
        assert key in reasons
    assert "no trajectory expert" in reasons["plan_quality"]
    assert rep["summary"]["follows_plan"] is None and rep["summary"]["action_mse_plan"] > 0
    assert json.loads((out / dg.REPORT).read_text())["plan_quality"] is None
    assert (out / dg.PLOT).read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no trajectory expert"):
        dg.NoisePlanPolicy(policy)
    with pytest.raises(ValueError, match="only robot datasets"):
        dg.diagnose_checkpoint(tmp_path / "baseline", [data["human"]], None, SMALL)


def test_bad_input_is_a_clear_error(data, tmp_path, capsys):
    run = str(data["run"])
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("not a dataset")
    # a LeRobot dataset without the endpoint trajectory (another project's dataset)
    other = write_synthetic(tmp_path / "other", "robot", episodes=1, length=10, image_size=32, fps=10)
    info = json.loads((other / "meta/info.json").read_text())
    del info["features"][C.TRAJECTORY_STATE]
    (other / "meta/info.json").write_text(json.dumps(info))
    cases = [
        (["--data", str(tmp_path / "nowhere")], "no such dataset folder"),
        (["--data", str(tmp_path / "junk")], "is not a traj2action dataset"),
        (["--data", str(other)], "'observation.trajectory_state' is missing"),
        (["--data", str(data["held_out"]), "--trials", "2"], "--trials N and --task T go together"),
        (["--data", str(data["held_out"]), "--episodes", "0"], "episodes must be >= 1"),
        (["--data", str(data["held_out"]), "--trials", "1", "--task", "srp"], "not on task 'srp'"),
        (["--data", str(data["held_out"]), "--trials", "1", "--task", "pwc"], "unknown task"),
    ]
    for args, message in cases:
        assert (
            main(["diagnose", "--checkpoint", run, "--out", str(tmp_path / "o"), "--no-progress", *args]) == 2
        )
        assert message in capsys.readouterr().err, message
    code = main(["diagnose", "--checkpoint", str(tmp_path), "--data", str(data["held_out"]), "--no-progress"])
    assert code == 2 and "not a checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_end_to_end_on_a_trained_checkpoint(data, tmp_path, capsys):
    out = tmp_path / "diag"
    args = ["diagnose", "--checkpoint", str(data["run"]), "--data", str(data["held_out"])]
    args += ["--data", str(data["human"]), "--samples", "12", "--batch-size", "8", "--episodes", "1"]
    assert main([*args, "--out", str(out), "--seed", "3", "--threads", "1", "--no-progress"]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)
    saved = json.loads((out / "diagnose.json").read_text())
    assert printed.pop("report") == str(out / "diagnose.json")
    assert printed == saved
    assert (out / "diagnose.png").read_bytes()[:4] == b"\x89PNG"
    assert saved["variant"] == "traj2action" and saved["settings"]["seed"] == 3
    assert saved["settings"]["episodes"] == 1 and saved["samples"] == {"robot": 12, "human": 12}
    assert [d["embodiment"] for d in saved["datasets"]] == ["robot", "human"]
    assert [r["t"] for r in saved["plan_sensitivity"]["by_time"]] == [0.9, 0.5, 0.2]
    assert saved["plan_sensitivity"]["swapped_observation"][-1] == C.ENVIRONMENT_STATE
    assert saved["closed_loop"] is None and "closed_loop" in saved["null_reasons"]
    for prefix in dg.PREFIX_MODES:
        assert all(
            np.isfinite(saved["teacher_forcing"][prefix][m]["action_mse"]) for m in dg.TRAJECTORY_MODES
        )
    # the human data trained the run, the held-out robot data did not
    assert len(saved["warnings"]) == 1 and "human" in saved["warnings"][0]
    assert "warning" in captured.err
    # --episodes 1: every frame drawn lies in the first episode of its dataset
    from traj2action.eval.evaluate import load_policy
    from traj2action.train.checkpoint import resolve_checkpoint

    policy = load_policy(resolve_checkpoint(data["run"]))
    samples = dg.open_samples([data["held_out"], data["human"]], policy.cfg)
    idx = dg.select_indices(samples, dg.DiagnoseConfig(samples=12, seed=3, episodes=1))
    for i in np.concatenate([idx["robot"], idx["human"]]):
        assert samples.locate(int(i))[1] == 0


def test_closed_loop_plan_against_noise_tokens():
    from traj2action.sim import make_env

    env_dim = make_env("pwb", render=False).environment_state_dim
    cfg = override(TINY, [f"environment_state_dim={env_dim}", "use_images=false"])
    torch.manual_seed(0)
    policy = build_policy(cfg, unit_stats(cfg)).eval()
    rep = dg.closed_loop(policy, "pwb", 1, max_steps=6)
    assert rep["trials"] == 1 and rep["metric"] == "success_rate"
    for mode in ("plan", "noise"):
        assert rep[mode]["summary"]["trials"] == 1 and len(rep[mode]["successes"]) == 1
    with pytest.raises(ValueError, match="not on task 'srp'"):
        dg.closed_loop(policy, "srp", 1, trained_tasks=["pick up the water bottle"])


def test_the_bodies_are_named_by_the_task_the_training_prompts_belong_to():
    assert dg._sim_task_of(["pick up the tomato and put it in the blue tray"]) == "ptt"
    assert dg._sim_task_of(["pick up the water bottle"]) == "pwb"
    assert (
        dg._sim_task_of(["pick up the water bottle", "stack the yellow and red rings on the pillar"]) is None
    )
    assert dg._sim_task_of(["fold the towel"]) is None and dg._sim_task_of([]) is None


class ClosesTheLoop(Traj2ActionPolicy):
    """The tiny policy as a proportional controller: its sampled chunk (exactly, whatever the Euler steps:
    the velocity field points at a fixed target) moves the endpoint, over its first ``horizon`` steps, by
    ``gain`` times body 0's position relative to it."""

    def __init__(self, cfg, stats, gain=0.0, horizon=4):
        super().__init__(cfg, stats)
        self.gain, self.horizon = gain, horizon

    def velocity(self, obs, x_act, x_traj, t, drop_prefix=None, has_action=None):
        rel = torch.as_tensor(obs[C.ENVIRONMENT_STATE])[:, :3]
        target = torch.zeros_like(x_act)
        target[..., :3] = self.gain / self.horizon * rel[:, None, :]
        v_act = (x_act - target) / t[:, None, None]
        return v_act, None if x_traj is None else 0.3 * x_traj

    def sample(self, observation, noise=None, num_steps=None, autocast_dtype=None, use_cache=True):
        return super().sample(observation, noise, num_steps, autocast_dtype, use_cache=False)


@pytest.mark.parametrize(("variant", "gain"), [("traj2action", 0.6), ("baseline", 0.6), ("baseline", 0.0)])
def test_endpoint_feedback_measures_the_share_of_a_displacement_taken_back(tmp_path, variant, gain):
    robot = write_synthetic(
        tmp_path / "robot", "robot", episodes=2, length=24, image_size=32, environment_state_dim=14, fps=10
    )
    cfg = override(TINY, [f"variant={variant}", "environment_state_dim=14"])
    torch.manual_seed(0)
    policy = ClosesTheLoop(cfg, unit_stats(cfg), gain=gain).eval()
    dcfg = dg.DiagnoseConfig(samples=8, batch_size=4, plot_samples=1, feedback_horizon_s=0.4)  # 4 steps
    rep = dg.diagnose(policy, dg.open_samples([robot], cfg), dcfg)
    fb = rep["endpoint_feedback"]
    assert fb["horizon_steps"] == 4 and fb["shift_m"] == 0.03
    measured = [fb[k]["gain"] for k in dg.FEEDBACK_PHASES if fb[k]["samples"]]
    assert measured and measured == pytest.approx([gain] * len(measured), abs=1e-4)
    assert rep["summary"]["feedback_gain"].keys() == set(dg.FEEDBACK_PHASES)
    assert f"take back {gain:.0%}" in " ".join(rep["summary"]["reading"])
    with pytest.raises(ValueError, match="feedback_shift_m"):
        dg.diagnose(policy, dg.open_samples([robot], cfg), dg.DiagnoseConfig(samples=4, feedback_shift_m=0))


def test_endpoint_feedback_needs_bodies_of_seven_dims(data):
    """The shared fixture's 6-dim environment state is no sim layout: the figure is null, with its reason,
    and the direct call says why."""
    policy = _policy()
    rep = dg.diagnose(policy, _samples(data, policy, "held_out"), SMALL)
    assert rep["endpoint_feedback"] is None and "7 dims per body" in rep["null_reasons"]["endpoint_feedback"]
    batch = {C.STATE: torch.zeros(2, 8), C.ENVIRONMENT_STATE: torch.zeros(2, 6)}
    with pytest.raises(ValueError, match="6 dims, not 7 per body"):
        dg.endpoint_feedback(policy, batch, {}, torch.zeros(2, 8, 7), 2, 0.03, 4)
