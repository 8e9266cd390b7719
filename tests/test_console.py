"""The web console as a person uses it: in a real headless browser (Debian's chromium + chromedriver through
Selenium; the browser tests are marked ``browser`` and skipped, saying why, where those are missing), and
its API and refusals without one."""

import argparse
import json
import shutil
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from traj2action.cli.console import build_console
from traj2action.console.server import ConsoleServer
from traj2action.data import Dataset


def _args(tmp: Path, checkpoint: Path | None = None) -> argparse.Namespace:
    return argparse.Namespace(
        robot=None, config=None, task="pwb", out=tmp / "data" / "recorded", episodes=2, checkpoint=checkpoint,
        trials=2, split="eval", max_steps=12, eval_out=tmp / "eval", data_root=[tmp / "data"], fast=True,
        host="127.0.0.1", port=0, seed=0,
    )  # fmt: skip


@pytest.fixture
def console(tmp_path, request):
    checkpoint = getattr(request, "param", None)
    c = build_console(_args(tmp_path, checkpoint(tmp_path) if checkpoint else None))
    server = ConsoleServer(c, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield c, f"http://127.0.0.1:{server.server_address[1]}", tmp_path
    server.shutdown()
    server.server_close()
    c.record.close()
    if c.evaluate is not None:
        c.evaluate.close()


def _post(base, path, body=None):
    req = urllib.request.Request(
        base + path, json.dumps(body or {}).encode(), {"Content-Type": "application/json"}
    )
    try:
        return 200, json.loads(urllib.request.urlopen(req, timeout=60).read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _get(base, path):
    return json.loads(urllib.request.urlopen(base + path, timeout=60).read())


def _until(fn, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = fn()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError("timed out")


def test_bad_requests_are_refused_with_a_reason(console):
    _, base, tmp = console
    assert _post(base, "/api/record/jump") == (
        400,
        {"error": "unknown button 'jump'; buttons: start, keep, discard, reset"},
    )
    code, err = _post(base, "/api/eval/setup", {"config_index": 0})
    assert code == 400 and "--checkpoint" in err["error"]
    req = urllib.request.Request(base + "/api/record/start", b"[1, 2]", {"Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=30)
    assert e.value.code == 400 and "JSON object" in json.loads(e.value.read())["error"]
    outside = tmp.parent / "elsewhere.txt"
    outside.write_text("secret")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{base}/files?path={outside}", timeout=30)
    assert e.value.code == 400  # files outside the data roots are not served
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{base}/static/../server.py", timeout=30)
    assert e.value.code == 404


def test_a_prompt_set_on_the_page_is_stored_with_the_next_episodes(console):
    _, base, tmp = console
    assert _post(base, "/api/record/prompt", {"prompt": "  "})[0] == 400
    assert _post(base, "/api/record/prompt", {"prompt": "lift the bottle gently"})[0] == 200
    _until(lambda: _get(base, "/api/state")["record"]["task"] == "lift the bottle gently")
    _post(base, "/api/record/start")
    _until(lambda: _get(base, "/api/state")["record"]["scripted_done"])
    _post(base, "/api/record/keep")
    _until(lambda: _get(base, "/api/state")["record"]["saved"] == 1)
    assert Dataset(tmp / "data" / "recorded").episodes[0]["tasks"] == ["lift the bottle gently"]


def test_an_unknown_task_is_refused_before_serving(tmp_path, capsys):
    from traj2action.cli.main import main

    assert main(["console", "--task", "pour", "--out", str(tmp_path / "d")]) == 2
    assert "unknown task 'pour'" in capsys.readouterr().err


def test_the_console_binds_to_loopback_by_default():
    from traj2action.cli.main import build_parser

    args = build_parser().parse_args(["console"])
    assert args.host == "127.0.0.1"


# ------------------------------------------------------------------------------------------- the browser
def _browser():
    pytest.importorskip("selenium", reason="selenium is not installed (make test-browser installs it)")
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        pytest.skip(
            "Debian's chromium and chromium-driver are not installed (make test-browser installs them)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1000"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _shot(browser, name: str) -> None:
    out = Path(__file__).resolve().parents[1] / "outputs" / "console"
    out.mkdir(parents=True, exist_ok=True)
    browser.save_screenshot(str(out / f"{name}.png"))


def _tiny_checkpoint(tmp: Path) -> Path:
    """A one-step tiny state policy trained on generated PWB data (its score does not matter here)."""
    from traj2action.cli.main import main
    from traj2action.data.synthetic import write_synthetic

    data = write_synthetic(
        tmp / "train_data", "robot", episodes=2, length=30, image_size=32, environment_state_dim=7
    )
    run = tmp / "run"
    args = [
        "train",
        "--preset",
        "tiny",
        "--robot",
        str(data),
        "--out",
        str(run),
        "--steps",
        "1",
        "--no-progress",
    ]
    assert main([*args, "model.use_images=false", "model.environment_state_dim=7"]) == 0
    return run


@pytest.mark.browser
def test_record_two_episodes_keep_one_discard_one_in_a_browser(console):
    from selenium.webdriver.common.by import By

    _, base, tmp = console
    browser = _browser()
    try:
        browser.get(base + "/#record")
        for k in range(2):
            browser.find_element(By.ID, "rec-start").click()
            _until(lambda: _get(base, "/api/state")["record"]["collecting"])
            # the scripted operator moves the arm; the page says when it is done
            _until(lambda: "finished" in browser.find_element(By.ID, "rec-scripted").text)
            if k == 0:
                _until(
                    lambda: (
                        browser.find_element(By.ID, "record-stream-left").get_attribute("naturalWidth") != "0"
                    )
                )
                _shot(browser, "record")
            browser.find_element(By.ID, "rec-keep" if k == 0 else "rec-discard").click()
            _until(
                lambda k=k: (
                    browser.find_element(By.ID, "rec-saved" if k == 0 else "rec-discarded").text == "1"
                )
            )
        rates = _get(base, "/api/state")["frame_rates"]["record"]
        assert rates["left"] > 5  # live preview, frames per second
    finally:
        browser.quit()
    ds = Dataset(tmp / "data" / "recorded")
    assert ds.num_episodes == 1 and ds.episodes[0]["collect_time_s"] > 0


@pytest.mark.browser
@pytest.mark.parametrize("console", [_tiny_checkpoint], indirect=True)
def test_a_two_trial_evaluation_in_a_browser_writes_evals_report(console):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    _, base, tmp = console
    browser = _browser()
    try:
        browser.get(base + "/#evaluate")
        _until(lambda: len(Select(browser.find_element(By.ID, "ev-config")).options) == 2)
        for k in (0, 1):
            Select(browser.find_element(By.ID, "ev-config")).select_by_value(str(k))
            browser.find_element(By.ID, "ev-setup").click()
            _until(lambda: browser.find_element(By.ID, "ev-start").is_enabled())
            browser.find_element(By.ID, "ev-start").click()
            _until(lambda k=k: _get(base, "/api/state")["evaluate"]["trials"][k]["row"] is not None)
        Select(browser.find_element(By.ID, "ev-config")).select_by_value("1")
        browser.find_element(By.ID, "ev-reason").send_keys("bottle slipped during set-up")
        browser.find_element(By.ID, "ev-redo").click()
        _until(lambda: _get(base, "/api/state")["evaluate"]["trials"][1]["row"] is None)
        browser.find_element(By.ID, "ev-setup").click()
        browser.find_element(By.ID, "ev-start").click()
        _until(
            lambda: (
                _get(base, "/api/state")["evaluate"]["done"] == 2
                and not _get(base, "/api/state")["evaluate"]["running"]
            )
        )
        browser.find_element(By.ID, "ev-finish").click()
        _until(lambda: browser.find_element(By.ID, "ev-report").text.endswith("report.json"))
        _until(lambda: browser.find_element(By.ID, "ev-done").text == "2")  # the page caught up
        _shot(browser, "evaluate")
    finally:
        browser.quit()
    report = json.loads((tmp / "eval" / "report.json").read_text())
    assert [t["config_index"] for t in report["trials"]] == [0, 1]
    assert (
        report["summary"]["trials"] == 2 and report["redone"][0]["reason"] == "bottle slipped during set-up"
    )
    assert set(report) >= {"checkpoint", "task", "variant", "config", "summary", "trials"}  # eval's report


@pytest.mark.browser
def test_the_dataset_page_shows_video_trajectory_and_keypoints(console):
    from selenium.webdriver.common.by import By

    from traj2action.sim.collection import collect

    _, base, tmp = console
    collect("pwb", "human", 1, tmp / "data" / "human", seed=0, image_size=32, progress=False)
    browser = _browser()
    try:
        browser.get(base + "/#datasets")
        _until(
            lambda: any(
                "human" in o.text for o in browser.find_elements(By.CSS_SELECTOR, "#ds-select option")
            )
        )
        for o in browser.find_elements(By.CSS_SELECTOR, "#ds-select option"):
            if o.text.endswith("human"):
                o.click()
        _until(lambda: browser.execute_script("return document.getElementById('ds-plot').naturalWidth") > 0)
        video = _until(lambda: browser.find_elements(By.ID, "ds-video-left"))[0]
        _until(lambda: browser.execute_script("return arguments[0].readyState", video) >= 2)  # frames decoded
        assert browser.find_elements(By.CSS_SELECTOR, "canvas.keypoints")  # the hand keypoints drawn over it
        assert "episode_index" in browser.find_element(By.ID, "ds-meta").text
        _shot(browser, "datasets")
    finally:
        browser.quit()


def test_buttons_pressed_in_quick_succession_reach_the_recorder_one_by_one():
    from traj2action.console.controllers import ConsoleTeleop
    from traj2action.robot.interfaces import DISCARD, START
    from traj2action.robot.teleop import ScriptedTeleop, demo_script

    class Still:
        def observe(self, render=True):
            return {}

    teleop = ConsoleTeleop(ScriptedTeleop(demo_script(1)), Still())
    teleop.events.put(START)
    teleop.events.put(DISCARD)
    assert teleop.read().events == {START} and teleop.collecting
    assert teleop.read().events == {DISCARD} and not teleop.collecting and not teleop.motion_done
