"""Fixtures of the Python package's tests: the command-line binary the package is
compared with, a small synthetic recording, its prepared snippets and a model trained
on them by the CLI. Everything is made once per session in a temporary folder.

The binary: ``INDOOR_GEONET_BIN``, else ``$CARGO_TARGET_DIR/release/indoor-geonet``,
else the repository's ``target/release/indoor-geonet`` (``cargo build --release``).
"""

import os
import pathlib
import shutil
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]

# The model every test shares: 3-frame snippets of 48x64 images (the tiny encoder).
SIZE = {"height": 48, "width": 64}


def _binary() -> str:
    env = os.environ.get("INDOOR_GEONET_BIN")
    if env:
        return env
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    candidate = target / "release" / "indoor-geonet"
    if candidate.exists():
        return str(candidate)
    found = shutil.which("indoor-geonet")
    if found:
        return found
    raise RuntimeError("no indoor-geonet binary: run `cargo build --release` or set INDOOR_GEONET_BIN")


@pytest.fixture(scope="session")
def cli():
    """Runs the command line; returns its standard output (fails the test on an error)."""
    binary = _binary()

    def run(*args):
        r = subprocess.run([binary, *map(str, args)], capture_output=True, text=True)
        if r.returncode != 0:
            raise AssertionError(f"indoor-geonet {' '.join(map(str, args))} failed:\n{r.stderr}")
        return r.stdout

    return run


@pytest.fixture(scope="session")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("indoor_geonet")


@pytest.fixture(scope="session")
def recording(cli, workdir):
    """A 24-frame synthetic corridor in the TUM RGB-D layout, 64x48."""
    out = workdir / "recording"
    cli("synth", "--out", out, "--frames", 24, "--width", 64, "--height", 48, "--seed", 3)
    return out


@pytest.fixture(scope="session")
def prepared(cli, recording, workdir):
    """The recording cut by the CLI into 3-frame snippets at stride 2, 48x64."""
    out = workdir / "prepared"
    cli("prepare", "--input", recording, "--out", out, "--snippet-len", 3, "--stride", 2, "--height", 48, "--width", 64)
    return out


def train_config(data, out_dir, steps=4):
    """A short unsupervised run of the tiny model, as a TOML table (a dict)."""
    return {
        "data": str(data),
        "out_dir": str(out_dir),
        "mode": "unsup",
        "max_steps": steps,
        "batch_size": 2,
        "log_every": 1,
        "checkpoint_every": steps,
        "seed": 5,
        "model": {"encoder": "tiny", "snippet_len": 3, **SIZE},
        "optim": {"lr": 1e-3},
    }


def write_toml(path, table):
    """A flat-or-one-level TOML writer for the configurations above (the standard
    library reads TOML but does not write it)."""
    lines, sections = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            sections.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for name, sub in sections:
        lines.append(f"\n[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in sub.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


@pytest.fixture(scope="session")
def trained(cli, prepared, workdir):
    """A model trained 4 steps by `indoor-geonet train`: (its config dict, its run folder)."""
    config = train_config(prepared, workdir / "run_cli")
    path = write_toml(workdir / "run_cli.toml", config)
    cli("train", "--config", path, "--quiet")
    return config, workdir / "run_cli"


@pytest.fixture(scope="session")
def checkpoint(trained):
    return trained[1] / "model.safetensors"


@pytest.fixture(scope="session")
def model(checkpoint):
    import indoor_geonet

    return indoor_geonet.Model.load(checkpoint)


def frame_paths(recording):
    """The recording's colour frames in time order (rgb.txt)."""
    lines = [line.split() for line in (recording / "rgb.txt").read_text().splitlines() if line and not line.startswith("#")]
    return [recording / parts[1] for parts in lines]
