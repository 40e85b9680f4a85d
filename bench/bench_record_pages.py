#!/usr/bin/env python3
"""Where the 144 MB record of a 2,000,000-step run gets its pages, and what each way costs.

    .venv/bin/python bench/bench_record_pages.py [--rows 2000000] [--repeats 3] [--pause 3]

For each page source, in a fresh process: a first allocation after ``--pause`` seconds of rest
(this VM's balloon driver hands free 2 MiB blocks back to the host after ~2 s: what a user's
first run meets), then ``--repeats`` more at once (steady: the pages the previous record just
freed). Each allocation is timed in two parts, wall and CPU (time.process_time) separately:
``get`` (allocate and, where the source does, fault in) and ``write`` (one pass writing every
element, as the loop's record does, faulting in what is left). The sources:

- ``numpy``: np.empty (numpy advises >= 4 MiB for transparent huge pages), faults on write;
- ``thp-populate``: an anonymous mapping advised MADV_HUGEPAGE, MADV_POPULATE_WRITE;
- ``4k-populate``: MADV_NOHUGEPAGE, MADV_POPULATE_WRITE (ehs_ros.simulator.record_array);
- ``4k-first-touch``: MADV_NOHUGEPAGE, faults on write;
- ``map-populate``: mmap(MAP_POPULATE) (the system's THP policy applies);
- ``4k-thread``: MADV_NOHUGEPAGE, faulted in by a second thread in 4 MiB pieces while the
  writing pass follows it (what ehs_ros.simulator.simulate does): ``get`` is 0, ``write``
  includes any wait for the thread.

The machine is shared: read the numbers with the load printed beside them. Not a test.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import mmap
import os
import subprocess
import sys
import threading
import time

import numpy as np

MADV_POPULATE_WRITE = getattr(mmap, "MADV_POPULATE_WRITE", 23)
SOURCES = ("numpy", "thp-populate", "4k-populate", "4k-first-touch", "map-populate", "4k-thread")
PIECE = 4 << 20


def _mapping(n_bytes: int, advice: int | None, flags: int = 0) -> mmap.mmap:
    buffer = mmap.mmap(-1, n_bytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | flags)
    if advice is not None:
        buffer.madvise(advice)
    return buffer


def one(source: str, rows: int, cols: int) -> dict:
    n_bytes = rows * cols * 8
    w0, c0 = time.perf_counter(), time.process_time()
    keep = None
    thread = None
    if source == "numpy":
        array = np.empty((rows, cols))
    else:
        if source == "thp-populate":
            buffer = _mapping(n_bytes, mmap.MADV_HUGEPAGE)
            buffer.madvise(MADV_POPULATE_WRITE)
        elif source == "4k-populate":
            buffer = _mapping(n_bytes, mmap.MADV_NOHUGEPAGE)
            buffer.madvise(MADV_POPULATE_WRITE)
        elif source == "4k-first-touch":
            buffer = _mapping(n_bytes, mmap.MADV_NOHUGEPAGE)
        elif source == "map-populate":
            buffer = _mapping(n_bytes, None, mmap.MAP_POPULATE)
        else:                                    # 4k-thread
            buffer = _mapping(n_bytes, mmap.MADV_NOHUGEPAGE)
        keep = buffer
        array = np.frombuffer(buffer, dtype=np.float64).reshape(rows, cols)
        if source == "4k-thread":
            madvise = ctypes.CDLL(None, use_errno=True).madvise
            madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
            base = array.__array_interface__["data"][0]
            done = [0]
            cond = threading.Condition()

            def run() -> None:
                for lo in range(0, n_bytes, PIECE):
                    madvise(base + lo, min(PIECE, n_bytes - lo), MADV_POPULATE_WRITE)
                    with cond:
                        done[0] = min(n_bytes, lo + PIECE)
                        cond.notify_all()
            thread = threading.Thread(target=run)
            thread.start()
    w1, c1 = time.perf_counter(), time.process_time()
    flat = array.reshape(-1)
    step = PIECE // 8
    for lo in range(0, flat.size, step):
        if thread is not None:
            with cond:
                while done[0] < min(n_bytes, (lo + step) * 8):
                    cond.wait()
        flat[lo:lo + step] = 1.0
    if thread is not None:
        thread.join()
    w2, c2 = time.perf_counter(), time.process_time()
    del array, flat, keep
    return {"get_wall": w1 - w0, "get_cpu": c1 - c0, "write_wall": w2 - w1, "write_cpu": c2 - c1}


def child(source: str, rows: int, repeats: int, pause: float) -> None:
    time.sleep(pause)
    results = [one(source, rows, 9) for _ in range(1 + repeats)]
    print(json.dumps(results))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pause", type=float, default=3.0)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.child, args.rows, args.repeats, args.pause)
        return 0
    print(f"record {args.rows:,} x 9 float64 = {args.rows * 72 / 1e6:.0f} MB; load {os.getloadavg()}")
    print(f"{'source':16s} {'first: get+write wall (cpu) [ms]':38s} "
          f"steady (min of {args.repeats}): get+write wall (cpu)")
    for source in SOURCES:
        out = subprocess.run([sys.executable, __file__, "--child", source, "--rows", str(args.rows), "--repeats",
                              str(args.repeats), "--pause", str(args.pause)], capture_output=True, text=True,
                             check=True).stdout
        runs = json.loads(out)
        first, steady = runs[0], runs[1:]

        def fmt(r: dict) -> str:
            return (f"{r['get_wall'] * 1e3:5.0f}+{r['write_wall'] * 1e3:4.0f} "
                    f"({r['get_cpu'] * 1e3:4.0f}+{r['write_cpu'] * 1e3:4.0f})")
        best = min(steady, key=lambda r: r["get_wall"] + r["write_wall"])
        print(f"{source:16s} {fmt(first):38s} {fmt(best)}   load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
