"""Throughput and peak memory of `cerevla-data convert` against pyarrow doing the same read and write.

    python benchmarks/bench_convert.py [--frames 1000000] [--files 8] [--repeat 3]

Generates a v3.0-layout dataset (6-d state/action, one row group per episode as LeRobot writes it)
in a temp dir, then runs, each in a fresh subprocess so peak RSS is its own:
(a) our convert (read meta, check, map, write frames.parquet);
(b) what a user would write with pyarrow instead: read the same 7 columns of the same files in
    the same batches and write them with the same frames schema (fixed-size lists, task strings
    looked up from task_index, success per episode) and the same zstd compression: the same table,
    without the checks. The column list and schema are handed to it, untimed.
Prints frames/s for both, the ratio ours/pyarrow (goal >= 0.8), each child's peak RSS, and a JSON
line last.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EPISODE_FRAMES = 500


def _plain(src: Path, out: Path) -> int:
    """pyarrow alone: the same columns in, the same schema out (the mapping is known ahead, untimed below)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    columns, schema, sources, tasks = _PLAIN_SETUP
    files = sorted(src.glob("data/chunk-*/file-*.parquet"))
    keys, values = pa.array(list(tasks), pa.int64()), pa.array(list(tasks.values()), pa.string())
    # success is per episode in the frames table (any frame's): one pass over two columns first.
    flags = pa.concat_tables(pq.read_table(f, columns=["episode_index", sources["success"]]) for f in files)
    per_episode = flags.group_by("episode_index").aggregate([(sources["success"], "any")]).combine_chunks()
    episode_keys, episode_any = per_episode["episode_index"].chunk(0), per_episode[f"{sources['success']}_any"].chunk(0)
    rows = 0
    with pq.ParquetWriter(out, schema, compression="zstd") as writer:
        for path in files:
            for batch in pq.ParquetFile(path).iter_batches(batch_size=65_536, columns=columns):
                derived = {
                    "task": values.take(pc.index_in(batch["task_index"], value_set=keys)),
                    "success": episode_any.take(pc.index_in(batch["episode_index"], value_set=episode_keys)),
                }
                cols = [derived[n] if n in derived else batch[sources[n]].cast(schema.field(n).type) for n in schema.names]
                writer.write_batch(pa.RecordBatch.from_arrays(cols, schema=schema))
                rows += batch.num_rows
    return rows


_PLAIN_SETUP: tuple = ()


def _plain_setup(src: Path) -> tuple:
    from cerevla_data.lerobot_io.convert import INDEX_COLUMNS
    from cerevla_data.lerobot_io.mapping import detect, frames_schema
    from cerevla_data.lerobot_io.meta import read_meta

    meta = read_meta(src)
    mapping = detect(meta)
    sources = {**{c: c for c in INDEX_COLUMNS}, **mapping.columns}
    columns = list(dict.fromkeys(sources.values()))
    return columns, frames_schema(meta, mapping), sources, meta.tasks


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
    global _PLAIN_SETUP
    work = {"ours": _ours, "plain": _plain}[kind]
    import pyarrow.parquet  # noqa: F401  (import cost is not conversion cost)

    import cerevla_data.lerobot_io  # noqa: F401

    if kind == "plain":
        _PLAIN_SETUP = _plain_setup(src)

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

    import pyarrow.parquet as pq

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
        same = pq.read_table(Path(tmp) / "plain.parquet").equals(pq.read_table(Path(tmp) / "ours.parquet"))
        for kind, label in (("plain", "pyarrow, same columns"), ("ours", "cerevla-data convert")):
            r = best[kind]
            print(f"{label:<22} {rate[kind]:>12,.0f} frames/s  {r['seconds']:6.2f} s  "
                  f"peak RSS {r['rss_mb']:6.0f} MiB (after imports {r['rss_before_mb']:.0f} MiB)")
        ratio = rate["ours"] / rate["plain"]
        print(f"ratio ours/pyarrow: {ratio:.2f} (goal >= 0.8); same table contents: {same}")
        print(json.dumps({"frames": best["ours"]["frames"], "files": args.files,
                          "ours_frames_per_s": round(rate["ours"]), "pyarrow_frames_per_s": round(rate["plain"]),
                          "ours_over_pyarrow": round(ratio, 3), "same_table": same,
                          "ours_peak_rss_mb": round(best["ours"]["rss_mb"]), "pyarrow_peak_rss_mb": round(best["plain"]["rss_mb"]),
                          "loadavg": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
