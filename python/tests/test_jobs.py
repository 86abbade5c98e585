"""prepare, train and experiment from Python: the CLI's results, and Ctrl-C."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import indoor_geonet as ig
from conftest import train_config


def test_prepare_from_python_writes_what_the_cli_writes(cli, recording, prepared, workdir):
    out = workdir / "prepared_py"
    summary = ig.prepare(recording, out, snippet_len=3, stride=2, height=48, width=64)
    assert summary["written"] > 0 and summary["train"] + summary["val"] <= summary["written"]
    for name in ["train.txt", "val.txt", "snippets.json", "manifest.sha256"]:
        assert (out / name).read_text() == (prepared / name).read_text(), name
    cli("prepare", "--out", out, "--verify")
    again = ig.prepare(recording, out, snippet_len=3, stride=2, height=48, width=64)
    assert again["written"] == 0 and again["existing"] == summary["written"]


def test_train_from_python_writes_the_cli_checkpoint(trained, workdir):
    config, cli_run = trained
    py_run = workdir / "run_py"
    outcome = ig.train({**config, "out_dir": py_run, "init_from": None}, quiet=True)
    assert outcome["steps"] == config["max_steps"]
    assert outcome["model"] == str(py_run / "model.safetensors")
    assert (py_run / "model.safetensors").read_bytes() == (cli_run / "model.safetensors").read_bytes()
    assert outcome["last_validation"] is None or "photometric" in json.dumps(outcome["last_validation"])
    # A TOML file and overrides, as `train --config FILE --set ...`.
    toml_run = workdir / "run_toml"
    outcome = ig.train(cli_run / "config.toml", overrides=[f"out_dir={toml_run}"], quiet=True)
    assert (toml_run / "model.safetensors").read_bytes() == (cli_run / "model.safetensors").read_bytes()


def test_ctrl_c_stops_training_with_a_checkpoint_and_resume_goes_on(prepared, workdir):
    out = workdir / "run_interrupted"
    config = train_config(prepared, out, steps=100000)
    config["checkpoint_every"] = 100000
    # Python's own Ctrl-C handler, installed even where the test runs with SIGINT
    # ignored (a process started in the background by a non-interactive shell inherits
    # that, and Python then leaves SIGINT alone).
    script = textwrap.dedent(f"""
        import signal
        signal.signal(signal.SIGINT, signal.default_int_handler)
        import indoor_geonet as ig
        ig.train({config!r}, quiet=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    log = out / "log.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.exists() and log.read_text().count('"kind":"train"') >= 2):
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert "KeyboardInterrupt" in stderr and "stopped on request" in stderr, stderr
    checkpoints = sorted(p.name for p in (out / "checkpoints").iterdir() if p.suffix == ".json")
    assert checkpoints, "no checkpoint written at the stop"
    stopped_at = max(json.loads(line)["step"] for line in log.read_text().splitlines() if '"kind":"train"' in line)
    outcome = ig.train(config, overrides=[f"max_steps={stopped_at + 2}"], resume=True, quiet=True)
    assert outcome["steps"] == stopped_at + 2


def test_experiment_from_python_returns_its_metrics(recording, workdir):
    out = workdir / "experiment"
    metrics = ig.experiment(recording, recording, out, train_frames="0:16", test_frames="16:", stride=2,
                            unsup_steps=2, wsup_steps=2, pose_refine=0, quiet=True)
    assert metrics == json.loads((out / "metrics.json").read_text())
    assert (out / "report.md").exists()
    assert {"unsup", "wsup", "supervised"} <= set(metrics["models"])
