"""`epg build`, `epg info`, `epg merge`: outputs, and user mistakes as one-line errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hardening import assert_same_bytes
from scipy.spatial.transform import Rotation

from epg.cli.main import main
from epg.encoders import choice
from epg.encoders.histogram import ColorHistogramEncoder
from epg.geometry.trajectory import random_walk


def write_folder_dataset(root: Path, n: int = 300, seed: int = 0) -> Path:
    """A generic-folder dataset: camera.json, poses.csv and small images."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    (root / "camera.json").write_text(json.dumps(
        {"fx": 40, "fy": 40, "cx": 32, "cy": 24, "width": 64, "height": 48, "up": [0, 0, 1]}))
    poses, times = random_walk(n, seed=seed, bound=2.0)
    rng = np.random.default_rng(seed)
    with open(root / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"])
        for i, (T, t) in enumerate(zip(poses, times)):
            name = f"images/{i:05d}.png"
            cv2.imwrite(str(root / name), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            w.writerow([name, f"{t:.6f}", *T[:3, 3], *q])
    return root


TOY = ("--semantic", "none", "--localization", "color-histogram")
"""Fast encoders for tests that are not about the encoders."""


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "epg.cli.main", *args], capture_output=True,
                          text=True, timeout=120)


def assert_one_line_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit 2, no traceback, and the problem in exactly one line: the last one (progress lines
    such as the detected format may come before it)."""
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1 and errors[0] == lines[-1], result.stderr
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_folder_dataset(tmp_path_factory.mktemp("data") / "walk")


class TestBuildAndInfo:
    def test_build_then_info_json(self, folder: Path, tmp_path: Path) -> None:
        out = tmp_path / "m.epg"
        assert main(["build", str(folder), "-o", str(out), "--quiet", "--dl", "0.5", *TOY]) == 0
        result = run_cli("info", str(out), "--json")
        assert result.returncode == 0, result.stderr
        info = json.loads(result.stdout)
        for key in ("nodes", "frames_seen", "frames_encoded", "node_table_bytes",
                    "model_state_bytes", "grid", "encoders"):
            assert key in info
        assert info["frames_seen"] == 300 and 0 < info["nodes"] == info["frames_encoded"] < 300
        assert info["grid"] == {"dl": 0.5, "dtheta_deg": 30.0, "dphi_deg": 30.0, "up": [0.0, 0.0, 1.0]}
        assert info["encoders"]["localization"]["name"] == "color-histogram"
        text = run_cli("info", str(out))
        assert "nodes" in text.stdout and "node table" in text.stdout

    def test_says_which_format_and_encoders_it_uses(self, folder: Path, tmp_path: Path) -> None:
        result = run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"), *TOY)
        assert result.returncode == 0, result.stderr
        assert "format folder (detected)" in result.stderr
        assert "localization encoder: color-histogram (named" in result.stderr
        assert "semantic encoder: none" in result.stderr
        assert "environment: indoor (dataset): dl 0.4 m, bundle vote sigma 0.45 m" in result.stderr

    def test_quiet_prints_its_result_and_warnings_only(self, folder: Path, tmp_path: Path) -> None:
        result = run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"), "-q", *TOY)
        assert result.returncode == 0 and result.stdout == ""
        lines = result.stderr.splitlines()
        assert lines[-1].startswith(f"wrote {tmp_path / 'm.epg'}: ")
        assert all(line.startswith("warning: ") for line in lines[:-1]), lines

    def test_frames_and_policy_options(self, folder: Path, tmp_path: Path) -> None:
        out = tmp_path / "m.epg"
        assert main(["build", str(folder), "-o", str(out), "--quiet", "--frames", "0:100",
                     "--policy", "keep-best", "--min-revisit-s", "2", "--localization", "none",
                     "--semantic", "none"]) == 0
        info = json.loads(run_cli("info", str(out), "--json").stdout)
        assert info["frames_seen"] == 100 and info["encoders"] == {}
        assert info["build"]["config"]["policy"] == "keep-best"

    def test_two_datasets_with_offsets_then_merge(self, folder: Path, tmp_path: Path) -> None:
        both = tmp_path / "both.epg"
        assert main(["build", str(folder), str(folder), "-o", str(both), "--quiet", *TOY,
                     "--offset", "0,0,0", "--offset", "20,0,0"]) == 0
        single = tmp_path / "one.epg"
        assert main(["build", str(folder), "-o", str(single), "--quiet", *TOY]) == 0
        merged = tmp_path / "merged.epg"
        assert main(["merge", str(single), str(single), "-o", str(merged), "--offset", "20,0,0"]) == 0
        info_both = json.loads(run_cli("info", str(both), "--json").stdout)
        info_merged = json.loads(run_cli("info", str(merged), "--json").stdout)
        assert info_both["nodes"] == info_merged["nodes"] == 2 * json.loads(
            run_cli("info", str(single), "--json").stdout)["nodes"]


class TestUserMistakes:
    def test_missing_dataset(self, tmp_path: Path) -> None:
        out = tmp_path / "m.epg"
        assert_one_line_error(run_cli("build", str(tmp_path / "nowhere"), "-o", str(out)), "nowhere")
        assert not out.exists()

    def test_unknown_format(self, folder: Path, tmp_path: Path) -> None:
        assert_one_line_error(run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"),
                                      "--format", "lidar"), "lidar")

    def test_output_in_missing_folder(self, folder: Path, tmp_path: Path) -> None:
        assert_one_line_error(run_cli("build", str(folder), "-o", str(tmp_path / "no" / "m.epg")),
                              "does not exist")

    def test_unreadable_image(self, tmp_path: Path) -> None:
        data = write_folder_dataset(tmp_path / "broken", n=120)
        for image in (data / "images").iterdir():
            image.write_bytes(b"not a png")
        out = tmp_path / "m.epg"
        assert_one_line_error(run_cli("build", str(data), "-o", str(out), *TOY), "cannot decode image")
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]

    def test_bad_pose_file(self, tmp_path: Path) -> None:
        data = write_folder_dataset(tmp_path / "badposes", n=20)
        lines = (data / "poses.csv").read_text().splitlines()
        lines[5] = "images/00004.png,0.13,1.0,oops,0,0,0,0,1"
        (data / "poses.csv").write_text("\n".join(lines) + "\n")
        assert_one_line_error(run_cli("build", str(data), "-o", str(tmp_path / "m.epg")), "poses.csv")

    def test_bad_grid_values(self, folder: Path, tmp_path: Path) -> None:
        assert_one_line_error(run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"), "--dl", "0"),
                              "--dl", "must be positive")
        assert_one_line_error(run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"),
                                      "--up", "0,0"), "--up")

    def test_unknown_encoder(self, folder: Path, tmp_path: Path) -> None:
        assert_one_line_error(run_cli("build", str(folder), "-o", str(tmp_path / "m.epg"),
                                      "--semantic", "none", "--localization", "nope"),
                              "unknown encoder 'nope'")

    def test_info_on_a_non_map(self, tmp_path: Path) -> None:
        junk = tmp_path / "x.epg"
        junk.write_text("hello")
        assert_one_line_error(run_cli("info", str(junk)), "not an epg map")
        assert_one_line_error(run_cli("info", str(tmp_path / "none.epg")), "no such map")


class InterruptingEncoder(ColorHistogramEncoder):
    """Sends SIGTERM to its own process after the first batch, like `kill` would."""

    def encode(self, images):
        out = super().encode(images)
        os.kill(os.getpid(), signal.SIGTERM)
        return out


class TestInterrupt:
    def test_killed_build_leaves_no_map(self, folder: Path, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setattr(choice, "create_encoder", lambda name, **kw: InterruptingEncoder())
        out = tmp_path / "m.epg"
        previous = signal.getsignal(signal.SIGTERM)
        try:
            assert main(["build", str(folder), "-o", str(out), "--quiet", "--semantic", "none",
                         "--localization", "color-histogram"]) == 130
        finally:
            signal.signal(signal.SIGTERM, previous)
        assert list(tmp_path.iterdir()) == []


SLOW_TEARDOWN_BUILD = """
import atexit
import os
import signal
import sys
import time

import epg.encoders.choice as choice
from epg.encoders.histogram import ColorHistogramEncoder


class Interrupting(ColorHistogramEncoder):
    def encode(self, images):
        out = super().encode(images)
        os.kill(os.getpid(), signal.SIGTERM)
        return out


choice.create_encoder = lambda name, **kw: Interrupting()
atexit.register(time.sleep, 60)  # a teardown as slow as torch's last garbage collection under load
from epg.cli.main import main

sys.argv = ["epg", *sys.argv[1:]]
sys.exit(main())
"""


def test_sigterm_ends_the_epg_process_without_its_teardown(folder: Path, tmp_path: Path) -> None:
    """As the `epg` program, a build that SIGTERM interrupted ends once it unwound: the
    interpreter's teardown (atexit, the last garbage collection) is not waited for."""
    script = tmp_path / "slow_teardown.py"
    script.write_text(SLOW_TEARDOWN_BUILD)
    out = tmp_path / "m.epg"
    result = subprocess.run([sys.executable, str(script), "build", str(folder), "-o", str(out), "-q", *TOY],
                            capture_output=True, text=True, timeout=45)  # old code: sleeps 60 s at exit
    assert result.returncode == 130, result.stderr
    assert "epg build: interrupted" in result.stderr or "epg build: terminated" in result.stderr
    assert "Traceback" not in result.stderr and not out.exists()


BLOCKED_BUILD = """
import sys
from pathlib import Path

import epg.data.frame as frame

def blocking_read(path, *args, **kwargs):
    Path(sys.argv[2]).write_text("reading")
    with open(sys.argv[1], "rb") as f:  # a FIFO nobody writes to: blocks this worker thread
        f.read()

frame.read_image_file = blocking_read
from epg.cli.main import main

sys.exit(main(sys.argv[3:]))
"""


class TestBlockingInputs:
    def test_a_fifo_as_image_is_refused_not_waited_for(self, tmp_path: Path) -> None:
        root = write_folder_dataset(tmp_path / "ds", n=20)
        image = root / "images" / "00007.png"
        image.unlink()
        os.mkfifo(image)
        result = run_cli("build", str(root), "-o", str(tmp_path / "m.epg"), "--quiet", *TOY)
        assert_one_line_error(result, "00007.png", "FIFO", "regular files only")
        assert not (tmp_path / "m.epg").exists()

    def test_sigterm_ends_a_build_blocked_in_a_worker_thread(self, tmp_path: Path) -> None:
        import time

        root = write_folder_dataset(tmp_path / "ds", n=20)
        fifo, marker = tmp_path / "pipe", tmp_path / "reading"
        os.mkfifo(fifo)
        script = tmp_path / "blocked_build.py"
        script.write_text(BLOCKED_BUILD)
        out = tmp_path / "m.epg"
        child = subprocess.Popen([sys.executable, str(script), str(fifo), str(marker), "build", str(root),
                                  "-o", str(out), "--quiet", *TOY], stderr=subprocess.PIPE, text=True)
        try:
            for _ in range(1200):  # until a worker thread blocks in the read (at most 120 s)
                if marker.exists() or child.poll() is not None:
                    break
                time.sleep(0.1)
            assert marker.exists(), child.stderr.read() if child.poll() is not None else "never read"
            time.sleep(0.2)
            child.send_signal(signal.SIGTERM)
            rc = child.wait(timeout=10)  # old code: waits for the blocked thread forever
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
        err = child.stderr.read()
        assert rc == 130, err
        assert "terminated" in err or "interrupted" in err, err
        assert "Traceback" not in err and not out.exists()


@pytest.mark.realdata
class TestRedKitchen:
    def test_two_builds_without_flags_are_byte_identical_and_answer_text(
            self, redkitchen: Path, tmp_path: Path) -> None:
        a, b = tmp_path / "a.epg", tmp_path / "b.epg"
        for out in (a, b):
            assert main(["build", str(redkitchen), "-o", str(out), "--quiet"]) == 0
        assert_same_bytes(a, b)
        info = json.loads(run_cli("info", str(a), "--json").stdout)
        assert info["frames_seen"] == 1000 and 20 < info["nodes"] < 200
        assert info["sequences"][0]["format"] == "7scenes"
        assert {"semantic", "localization"} <= set(info["encoders"])  # a text query works
        result = run_cli("query", str(a), "a coffee machine", "--json")
        assert result.returncode == 0, result.stderr
        assert len(json.loads(result.stdout)["results"]) == 5


class TestFitVocab:
    def test_fitted_vocabulary_is_the_one_a_build_uses(self, folder: Path, tmp_path: Path) -> None:
        from epg.encoders.vlad import load_vocabulary
        from epg.graph.storage import load_map

        vocab = tmp_path / "vocab.safetensors"
        assert main(["fit-vocab", str(folder), "-o", str(vocab), "--localization", "rootsift-vlad",
                     "--images", "20"]) == 0
        centroids, meta = load_vocabulary(vocab)
        assert meta["encoder"] == "rootsift-vlad" and centroids.shape[0] > 1
        out = tmp_path / "m.epg"
        assert main(["build", str(folder), "-o", str(out), "--quiet", "--localization", "rootsift-vlad",
                     "--semantic", "none", "--vocab", str(vocab)]) == 0
        state = load_map(out).encoder_state["localization"]
        stored = next(v for k, v in state.items() if "centroid" in k)
        np.testing.assert_array_equal(np.asarray(stored), centroids)

    def test_encoder_without_vocabulary_is_refused(self, folder: Path, tmp_path: Path) -> None:
        assert_one_line_error(run_cli("fit-vocab", str(folder), "-o", str(tmp_path / "v.safetensors"),
                                      "--localization", "color-histogram"), "no vocabulary")


def test_main_puts_back_the_callers_sigterm_handler(tmp_path: Path) -> None:
    """A program that calls `epg.cli.main.main()` keeps its own SIGTERM handling afterwards."""
    import signal

    def mine(signum: int, frame: object) -> None:
        return None

    previous = signal.signal(signal.SIGTERM, mine)
    try:
        assert main(["info", str(tmp_path / "missing.epg")]) == 2
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, previous)
