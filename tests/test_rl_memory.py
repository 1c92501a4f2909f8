"""The trainer's memory metric counts its own RSS and its descendants' (the env workers)."""

import subprocess
import sys
import time

from lerobot_korr.rl.memory import resident_memory_mb

ALLOCATE_MB = 200


def test_worker_memory_is_counted_and_grows_with_the_worker():
    before = resident_memory_mb()
    assert before["memory/trainer_rss_mb"] > 10
    # Touch every page so the allocation is resident, not just reserved.
    code = (
        f"import time; b = bytearray({ALLOCATE_MB} * 2**20); b[::4096] = b'x' * len(b[::4096]); "
        "print('ok', flush=True); time.sleep(60)"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"
        time.sleep(0.1)
        during = resident_memory_mb()
    finally:
        child.kill()
        child.wait()
    grown = during["memory/workers_rss_mb"] - before["memory/workers_rss_mb"]
    assert ALLOCATE_MB * 0.9 <= grown <= ALLOCATE_MB * 1.5, grown
    after = resident_memory_mb()
    assert after["memory/workers_rss_mb"] <= before["memory/workers_rss_mb"] + 1
