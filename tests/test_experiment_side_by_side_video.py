"""experiments/side_by_side_video.py: two policies on the same seed as one GIF, each side labelled and
held on its last frame once its episode ends."""

import pytest
from experiment_modules import load_experiment
from PIL import Image
from rl_fixtures import make_tiny_base


def test_two_policies_side_by_side_on_one_seed(tmp_path, capsys):
    video = load_experiment("side_by_side_video")
    left = make_tiny_base(tmp_path / "left", seed=0)
    right = make_tiny_base(tmp_path / "right", seed=1)
    out = tmp_path / "docs" / "pair.gif"
    video.main(
        [
            f"--left={left}",
            f"--right={right}",
            "--seed=7",
            "--disturbance",
            "--size=48",
            "--every=2",
            "--episode_length=6",
            f"--output={out}",
        ]
    )
    gif = Image.open(out)
    # 6 steps, one frame every 2 (steps 0, 2, 4) and the final state: 4 frames, two sides of 48 pixels.
    assert (gif.n_frames, gif.size) == (4, (96, 48))
    assert gif.info["duration"] == 100  # 2 control steps at 10 Hz, played at twice real time
    printed = capsys.readouterr().out
    assert printed.count("failure after 6 steps") == 2 and "4 frames" in printed


def test_bad_arguments_are_refused(tmp_path):
    video = load_experiment("side_by_side_video")
    with pytest.raises(SystemExit):
        video.main(["--every=0", f"--output={tmp_path / 'x.gif'}"])
