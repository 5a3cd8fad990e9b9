"""The worker allocator settings: large temporaries stay on the heap after tuning."""

import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")

# Allocates and frees a 4 MB array the way a task's temporaries come and go, then reports
# how many more bytes glibc holds in mmapped chunks while a fresh 4 MB array is alive (mallinfo2).
PROBE = textwrap.dedent("""
    import ctypes, json, sys
    import numpy as np
    from fmapflow.workflow.allocator import tune_allocator

    class MallInfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
            "uordblks", "fordblks", "keepcost")]

    libc = ctypes.CDLL("libc.so.6")
    if not hasattr(libc, "mallinfo2"):
        print(json.dumps(None)); sys.exit()
    libc.mallinfo2.restype = MallInfo2

    def mapped_while_alive():
        for _ in range(3):
            a = np.ones(1 << 19); del a
        base = libc.mallinfo2().hblkhd
        a = np.ones(1 << 19)
        out = libc.mallinfo2().hblkhd - base
        del a
        return out

    before = mapped_while_alive()
    tuned = tune_allocator()
    again = tune_allocator()
    print(json.dumps({"before": before, "after": mapped_while_alive(), "tuned": tuned,
                      "again": again}))
""")


def _probe(**env) -> dict | None:
    import json

    out = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_tuning_keeps_large_temporaries_off_mmap_under_the_nanny_setting():
    # the environment Dask's nanny gives every worker
    r = _probe(MALLOC_TRIM_THRESHOLD_="65536", FMAPFLOW_MALLOC_TUNING="1")
    if r is None:
        pytest.skip("glibc without mallinfo2")
    assert r["tuned"] and r["again"]
    assert r["before"] >= 4 * 1024 * 1024  # the nanny setting: every 4 MB array mmapped
    assert r["after"] < 1024 * 1024  # tuned: served from the heap


def test_tuning_can_be_switched_off():
    r = _probe(MALLOC_TRIM_THRESHOLD_="65536", FMAPFLOW_MALLOC_TUNING="0")
    if r is None:
        pytest.skip("glibc without mallinfo2")
    assert r["tuned"] is False
    assert r["after"] >= 4 * 1024 * 1024


RELEASE = textwrap.dedent("""
    import json
    import numpy as np
    from fmapflow.workflow.allocator import release_free_memory, tune_allocator

    def rss_mib():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20

    tune_allocator()
    keep = [np.ones(1 << 17) for _ in range(96)]  # 96 x 1 MiB, on the heap once tuned
    held = rss_mib()
    del keep
    freed = rss_mib()
    released = release_free_memory()
    print(json.dumps({"held": held, "freed": freed, "after": rss_mib(),
                      "released": released}))
""")


def test_free_heap_goes_back_to_the_os_when_a_task_ends():
    import json

    out = subprocess.run([sys.executable, "-c", RELEASE], capture_output=True, text=True,
                         check=True, env={**os.environ, "FMAPFLOW_MALLOC_TUNING": "1"})
    r = json.loads(out.stdout)
    assert r["released"]
    assert r["held"] - r["freed"] < 32  # below the trim threshold: kept by malloc
    assert r["freed"] - r["after"] > 64  # malloc_trim returned it


def test_tasks_stay_picklable_by_reference():
    import pickle

    from fmapflow.workflow import tasks

    for name in ("scan_batch", "solve_shape_group", "interlatent_task",
                 "solve_latent_group", "compose_batch"):
        fn = getattr(tasks, name)
        assert fn.__wrapped__.__name__ == name
        assert pickle.loads(pickle.dumps(fn)) is fn
