"""Throughput and peak memory of `cerevla-data convert` against pyarrow doing the same read and write.

    python benchmarks/bench_convert.py [--frames 1000000] [--files 8] [--repeat 3]

Generates a v3.0-layout dataset (6-d state/action, one row group per episode as LeRobot writes it)
in a temp dir, then runs, each in a fresh subprocess so peak RSS is its own:
(a) our convert (read meta, check, map, write frames.parquet, bounded memory);
(b) what a user would write with pyarrow instead, producing the same table (same 7 columns in; the
    frames schema out: fixed-size lists, task strings from task_index, per-episode success; zstd),
    without the checks, the column list and schema handed to it untimed, two ways:
    batch by batch into one writer (bounded memory, like ours), and every file read whole into
    memory and written with one write_table (simplest; memory grows with the dataset).
Prints frames/s and peak RSS of each, ours/pyarrow ratios (goal >= 0.8 against the bounded one),
whether all three tables are equal, and a JSON line last.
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


def _frames_batch(batch, setup: tuple, success):
    """One source batch in the frames schema: cast columns, task strings, per-episode success."""
    import pyarrow as pa
    import pyarrow.compute as pc

    _, schema, sources, (keys, values) = setup
    derived = {"task": values.take(pc.index_in(batch["task_index"], value_set=keys)),
               "success": success[1].take(pc.index_in(batch["episode_index"], value_set=success[0]))}
    cols = [derived[n] if n in derived else batch[sources[n]].cast(schema.field(n).type) for n in schema.names]
    return pa.Table.from_arrays(cols, schema=schema)


def _episode_success(files: list[Path], source: str) -> tuple:
    """(episode_index, any frame's success) over all files: one pass over the two columns."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    flags = pa.concat_tables(pq.read_table(f, columns=["episode_index", source]) for f in files)
    per = flags.group_by("episode_index").aggregate([(source, "any")]).combine_chunks()
    return per["episode_index"].chunk(0), per[f"{source}_any"].chunk(0)


def _pyarrow_stream(src: Path, out: Path) -> int:
    """pyarrow, bounded memory like ours: the same columns batch by batch into one writer."""
    import pyarrow.parquet as pq

    columns, schema, sources, _ = _SETUP
    files = sorted(src.glob("data/chunk-*/file-*.parquet"))
    success = _episode_success(files, sources["success"])
    rows = 0
    with pq.ParquetWriter(out, schema, compression="zstd") as writer:
        for path in files:
            for batch in pq.ParquetFile(path).iter_batches(batch_size=65_536, columns=columns):
                writer.write_table(_frames_batch(batch, _SETUP, success))
                rows += batch.num_rows
    return rows


def _pyarrow_whole(src: Path, out: Path) -> int:
    """pyarrow, simplest: every file read whole into memory, one write_table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns, schema, sources, _ = _SETUP
    files = sorted(src.glob("data/chunk-*/file-*.parquet"))
    table = pa.concat_tables(pq.read_table(f, columns=columns) for f in files)
    pq.write_table(_frames_batch(table, _SETUP, _episode_success(files, sources["success"])), out, compression="zstd")
    return table.num_rows


_SETUP: tuple = ()  # (columns, frames schema, frames column -> source column, task lookup), set untimed


def _plain_setup(src: Path) -> tuple:
    from cerevla_data.lerobot_io.convert import INDEX_COLUMNS
    from cerevla_data.lerobot_io.mapping import detect, frames_schema
    from cerevla_data.lerobot_io.meta import read_meta

    meta = read_meta(src)
    mapping = detect(meta)
    import pyarrow as pa

    sources = {**{c: c for c in INDEX_COLUMNS}, **mapping.columns}
    columns = list(dict.fromkeys(sources.values()))
    tasks = pa.array(list(meta.tasks), pa.int64()), pa.array(list(meta.tasks.values()), pa.string())
    return columns, frames_schema(meta, mapping), sources, tasks


def _generate(src: Path, frames: int, files: int) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from lerobot_fixtures import write_v30

    n_episodes = -(-frames // EPISODE_FRAMES)
    write_v30(src, [EPISODE_FRAMES] * n_episodes, n_files=files, row_group_rows=EPISODE_FRAMES)


def _ours(src: Path, out: Path) -> int:
    from cerevla_data.lerobot_io import convert

    return convert(src, out)["frames"]


SIDES = {"stream": ("pyarrow, batch by batch", _pyarrow_stream), "whole": ("pyarrow, whole table", _pyarrow_whole),
         "ours": ("cerevla-data convert", _ours)}


def child(kind: str, src: Path, out: Path) -> None:
    """Run one side and print {frames, seconds, rss_mb, rss_before_mb} as JSON."""
    global _SETUP
    work = SIDES[kind][1]
    import pyarrow.parquet  # noqa: F401  (import cost is not conversion cost)

    import cerevla_data.lerobot_io  # noqa: F401

    if kind != "ours":
        _SETUP = _plain_setup(src)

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
        for _ in range(args.repeat):  # interleaved, so drift in machine load hits every side
            for kind in SIDES:
                result = _run(kind, src, Path(tmp) / f"{kind}.parquet")
                if kind not in best or result["seconds"] < best[kind]["seconds"]:
                    best[kind] = result
        rate = {kind: r["frames"] / r["seconds"] for kind, r in best.items()}
        ours = pq.read_table(Path(tmp) / "ours.parquet")
        same = all(pq.read_table(Path(tmp) / f"{k}.parquet").equals(ours) for k in ("stream", "whole"))
        for kind, (label, _) in SIDES.items():
            r = best[kind]
            print(f"{label:<24} {rate[kind]:>12,.0f} frames/s  {r['seconds']:6.2f} s  "
                  f"peak RSS {r['rss_mb']:6.0f} MiB (after imports {r['rss_before_mb']:.0f} MiB)")
        ratio = {k: rate["ours"] / rate[k] for k in ("stream", "whole")}
        print(f"ours / pyarrow batch by batch: {ratio['stream']:.2f} (goal >= 0.8); ours / pyarrow whole table: "
              f"{ratio['whole']:.2f}; same table from all three: {same}")
        print(json.dumps({"frames": best["ours"]["frames"], "files": args.files, "same_table": same,
                          **{f"{k}_frames_per_s": round(v) for k, v in rate.items()},
                          **{f"ours_over_{k}": round(v, 3) for k, v in ratio.items()},
                          **{f"{k}_peak_rss_mb": round(r["rss_mb"]) for k, r in best.items()},
                          "loadavg": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
