"""Throughput and peak memory of `cerevla-data convert` against a plain pyarrow rewrite (the floor).

    .venv/bin/python benchmarks/bench_convert.py [--frames 1000000] [--files 8]

Generates a v3.0-layout dataset (6-d state/action, one row group per episode as LeRobot writes it)
in a temp dir, then runs, each in a fresh subprocess so peak RSS is its own:
(a) our convert (read, check, map, write frames.parquet), (b) pyarrow reading the same data files
and writing them into one Parquet file with the same compression. Prints frames/s for both, the
ratio ours/plain (goal >= 0.8) and each child's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EPISODE_FRAMES = 500


def _plain(src: Path, out: Path) -> int:
    """The same record batches copied into one file: no checks, no mapping (the fastest plain variant here)."""
    import pyarrow.parquet as pq

    files = sorted(src.glob("data/chunk-*/file-*.parquet"))
    rows = 0
    with pq.ParquetWriter(out, pq.read_schema(files[0]), compression="zstd") as writer:
        for path in files:
            for batch in pq.ParquetFile(path).iter_batches(batch_size=65_536):
                writer.write_batch(batch)
                rows += batch.num_rows
    return rows


def _generate(src: Path, frames: int, files: int) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from lerobot_fixtures import write_v30

    n_episodes = -(-frames // EPISODE_FRAMES)
    write_v30(src, [EPISODE_FRAMES] * n_episodes, n_files=files, row_group_rows=EPISODE_FRAMES)


def _ours(src: Path, out: Path) -> int:
    from cerevla_data.lerobot_io import convert

    return convert(src, out)["frames"]


def child(kind: str, src: Path, out: Path) -> None:
    """Run one side and print {frames, seconds, rss_mb, rss_before_mb} as JSON."""
    work = {"ours": _ours, "plain": _plain}[kind]
    import pyarrow.parquet  # noqa: F401  (import cost is not conversion cost)

    import cerevla_data.lerobot_io  # noqa: F401

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    started = time.perf_counter()
    frames = work(src, out)
    seconds = time.perf_counter() - started
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(json.dumps({"frames": frames, "seconds": seconds, "rss_mb": rss, "rss_before_mb": before}))


def _run(kind: str, src: Path, out: Path) -> dict:
    done = subprocess.run([sys.executable, __file__, "--child", kind, str(src), str(out)],
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--files", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=3, help="runs per side; the best is reported")
    parser.add_argument("--child", nargs=3, metavar=("KIND", "SRC", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--generate", type=Path, metavar="DIR", help="only write the dataset into DIR")
    args = parser.parse_args()
    if args.child:
        return child(args.child[0], Path(args.child[1]), Path(args.child[2]))
    if args.generate:
        return _generate(args.generate, args.frames, args.files)

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "dataset"
        n_episodes = -(-args.frames // EPISODE_FRAMES)
        started = time.perf_counter()
        # Generated in a child too: Linux carries a parent's peak RSS into its children's ru_maxrss.
        subprocess.run([sys.executable, __file__, "--generate", str(src), "--frames", str(args.frames),
                        "--files", str(args.files)], check=True)
        size = sum(p.stat().st_size for p in src.glob("data/*/*.parquet")) / 2**20
        print(f"dataset: {n_episodes * EPISODE_FRAMES} frames, {n_episodes} episodes, {args.files} files, "
              f"{size:.0f} MiB ({time.perf_counter() - started:.1f} s to generate)")
        best = {}
        for _ in range(args.repeat):  # interleaved, so drift in machine load hits both sides
            for kind in ("plain", "ours"):
                result = _run(kind, src, Path(tmp) / f"{kind}.parquet")
                if kind not in best or result["seconds"] < best[kind]["seconds"]:
                    best[kind] = result
        rate = {kind: r["frames"] / r["seconds"] for kind, r in best.items()}
        for kind, label in (("plain", "plain pyarrow rewrite"), ("ours", "cerevla-data convert")):
            r = best[kind]
            print(f"{label:<22} {rate[kind]:>12,.0f} frames/s  {r['seconds']:6.2f} s  "
                  f"peak RSS {r['rss_mb']:6.0f} MiB (after imports {r['rss_before_mb']:.0f} MiB)")
        print(f"ratio ours/plain: {rate['ours'] / rate['plain']:.2f} (goal >= 0.8)")


if __name__ == "__main__":
    main()
