"""SfM as a user sees it: errors name the user's input (not the temporary frame folder), COLMAP's own log lines go to
a file, and SIGTERM after pycolmap's import is Python's again (no glog stack dump)."""

import subprocess
import sys

import numpy as np
import pytest

from opformer_mf.capture.sfm import SfmConfig, SfmError, run_sfm
from opformer_mf.files import write_png

pytest.importorskip("pycolmap")


def test_sfm_error_names_the_input_and_colmap_logs_to_a_file(tmp_path, capfd):
    frames = tmp_path / "scratch" / "frames"
    rng = np.random.default_rng(0)
    names = []
    for i in range(3):  # unrelated noise images: no two-view geometry, no model
        names.append(f"{i:06d}.png")
        write_png(frames / names[-1], rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    log = tmp_path / "colmap.log"
    cfg = SfmConfig(max_num_features=256, num_threads=1, quiet=False)  # quiet=False: COLMAP says a lot at INFO
    with pytest.raises(SfmError) as e:
        run_sfm(frames, tmp_path / "scratch" / "sfm", names, cfg, name="my_video.mp4", log_path=log)
    assert str(e.value).startswith("my_video.mp4:") and str(tmp_path) not in str(e.value)
    assert log.is_file() and log.stat().st_size > 0
    assert ".cc:" not in capfd.readouterr().err  # no glog line ("I... feature_extraction.cc:498] ...") on the terminal


def test_sigterm_after_pycolmap_import_is_pythons():
    code = ("import os, signal, time\n"
            "def h(s, f): raise KeyboardInterrupt('term')\n"
            "signal.signal(signal.SIGTERM, h)\n"
            "from opformer_mf.capture.sfm import _pycolmap\n"
            "_pycolmap()\n"
            "try:\n"
            "    os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)\n"
            "except KeyboardInterrupt as e:\n"
            "    print('caught', e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "caught term" in r.stdout and "SIGTERM" not in r.stderr, r.stderr[-2000:]
