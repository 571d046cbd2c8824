"""`python -m bench.service_parity`: does the service, over HTTP, rank an evaluation's queries as the evaluation did?

`sparseshape evaluate run` describes and scores its queries in process; the service is checked from outside over
HTTP (issue 13: a held-out set "through the running service"). The two share the core, but not the path to it:
the service reads an uploaded file (`app.mesh_files`), applies its vertex budget, keeps a query's pieces by the
preset, ranks from its in-memory index and fuses complete queries with the vocabulary it ships. This bench
measures whether any of that changes a ranking:

1. a temporary service (uvicorn and ``--workers`` worker processes on a fresh SQLite database, the preset of the
   evaluation's JSON, ``top_k_max`` the library's size) or a running one (``--api``: its library must be the set);
2. every shape of FOLDER uploaded through the Python client (`sparseshape_client`) with its class as the label;
3. the JSON's queries re-made from its seeds (`sparseshape.evaluation.run.cut_seed`, the same cut as the run's),
   each uploaded to ``POST /v1/search`` as a file a modeler's tool would send (``--format``: the client's binary
   PLY in float64 by default; trimesh's PLY in float32, OBJ to 8 digits or OFF), the complete ones as
   ``GET /v1/shapes/{id}/similar``;
4. each query's leave-one-out first same-class rank (its own source dropped from the service's ranking, as the
   JSON's ``rank.ours``) paired with the JSON's, and for complete queries the first tier too.

    python -m bench.service_parity ../shared/data/sumner_poses \
        --evaluation docs/evaluation-sumner_poses-robust-bridge.json
    python -m bench.service_parity ../shared/data/watertight07 \
        --evaluation docs/evaluation-watertight07-robust-bridge.json \
        --per-class 2 --kinds cuts,holes,complete --format obj --out /tmp/parity.json

Prints, per kind and strength, the queries, both Top-3 rates, how many first-hit ranks and top-5 class lists are
identical and the discordant Top-3 outcomes, then every query whose first-hit rank or top-5 classes differ. Exit
status 0 when every query agrees, 1 when some differ (a finding, not a crash), 2 on a usage error. The shared sets
are research-only: nothing is written inside this repository unless ``--out`` says so (the output holds ranks,
classes and file names, no geometry).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from sparseshape.evaluation.run import cut_seed, read_dataset
from sparseshape.incomplete import PARTIAL_KINDS, IncompleteShape, incomplete_levels
from sparseshape.mesh import load_mesh
from sparseshape_client import Client, mesh_to_ply

ROOT = Path(__file__).resolve().parents[1]
# ply: the client's own writer (float64); the others as trimesh writes them by default (PLY in float32, OBJ to
# 8 digits, OFF exact), as a modeler's tool might
FORMATS = ("ply", "ply-float32", "obj", "off")


@dataclass(frozen=True)
class Paired:
    """One query's outcome in the evaluation's JSON and through the service."""

    id: str
    file: str
    kind: str
    strength: int
    evaluation_rank: int
    service_rank: int
    evaluation_ft: float | None = None
    service_ft: float | None = None
    evaluation_top5: tuple[str, ...] = ()
    service_top5: tuple[str, ...] = ()
    service_pieces: int | None = None
    service_ranking: str | None = None


# ---- the service ---------------------------------------------------------------------------------------


@contextmanager
def temporary_service(preset: str, max_iter: int, top_k_max: int, workers: int) -> Iterator[tuple[str, dict]]:
    """uvicorn and `workers` worker processes on a fresh SQLite database, the preset with K-SVD's iteration cap
    at `max_iter` (the evaluation's ``--max-iter``), the API's own linker off (`relink_all` links the whole set
    at once, as the evaluation's graph is made); yields the base URL and the environment of its settings."""
    import socket
    import subprocess

    import httpx

    from app.settings import Settings
    from app.store.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="sparseshape-parity-") as tmp:
        # the client rate limit is a per-client fairness rule; one bench client would only wait on it
        settings = Settings(data_dir=Path(tmp), preset=preset, ksvd_max_iter=max_iter, top_k_max=top_k_max,
                            log_level="WARNING",
                            index_refresh_s=0.2, client_rate_per_s=0, relink_interval_s=0)
        upgrade(settings)
        env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")} | settings.environment()
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        processes = [subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--host", "127.0.0.1",
             "--port", str(port), "--log-level", "warning"], env=env, cwd=ROOT)]
        processes += [subprocess.Popen([sys.executable, "-m", "workers", "--concurrency", "1"], env=env, cwd=ROOT)
                      for _ in range(workers)]
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or processes[0].poll() is not None:
                    raise RuntimeError("the temporary API did not become ready")
                time.sleep(0.2)
            yield url, env
        finally:
            for process in processes:
                process.terminate()
            for process in processes:
                process.wait(timeout=30)


def ingest(client: Client, folder: Path, rows: list[tuple[str, str]], version: str, timeout: float) -> dict[str, int]:
    """Upload every mesh of the set with its class; wait until each is ready. Returns file -> shape id.

    The first shape is waited for before the others are sent: a service under other parameters than the JSON's
    (`version`) is refused before it describes the whole set."""
    ids = {}
    for index, (file, label) in enumerate(rows):
        shape = client.upload(folder / "meshes" / file, label=label, name=file)
        if shape.duplicate:
            # the evaluation's library holds both copies (each its own candidate); the service keeps one per
            # content, so the copy goes in as the same geometry in another file format
            print(f"{file} has the bytes of a stored shape (id {shape.id}): uploaded again as binary PLY",
                  file=sys.stderr)
            mesh = trimesh.load(folder / "meshes" / file, process=False, force="mesh")
            data = mesh_to_ply(mesh.vertices, mesh.faces)
            shape = client.upload(data, label=label, name=file, filename=f"{file}.ply")
            if shape.duplicate:
                raise SystemExit(f"{file}: its PLY copy is a duplicate too (id {shape.id})")
        ids[file] = shape.id
        if index == 0:
            first = client.wait(shape.id, timeout=timeout)
            if first.params_version != version:
                raise SystemExit(f"the service describes under {first.params_version}, the JSON was made under "
                                 f"{version}: start it with the JSON's preset")
    deadline = time.monotonic() + timeout
    for file, shape_id in ids.items():
        shape = client.wait(shape_id, timeout=max(1.0, deadline - time.monotonic()))
        if shape.status != "ready":
            raise SystemExit(f"{file} ended {shape.status}: {shape.error}")
    return ids


def relink_all(env: dict) -> None:
    """`sparseshape relink --all` on the temporary service's database: every shape's links made against the
    whole set, as the evaluation's graph is (the API's linker, off here, makes them as shapes arrive)."""
    import subprocess

    done = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "relink", "--all"], env=env,
                          cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"relink failed: {done.stdout}{done.stderr}")
    print(done.stdout.strip().splitlines()[-1], file=sys.stderr)


def wait_for_index(client: Client, size: int, probe: tuple[np.ndarray, np.ndarray], timeout: float = 60) -> None:
    """Until the query process's index holds `size` shapes (it refreshes on a timer)."""
    deadline = time.monotonic() + timeout
    while True:
        held = client.search(probe, top_k=1).database_size
        if held == size:
            return
        if time.monotonic() > deadline:
            raise SystemExit(f"the service's index holds {held} shapes, not the {size} of the set")
        time.sleep(0.5)


def wait_for_links(client: Client, probe: tuple[np.ndarray, np.ndarray], timeout: float = 60) -> None:
    """Until the query process's index holds the links (a complete search walked and names no unlinked shape)."""
    deadline = time.monotonic() + timeout
    while True:
        result = client.search(probe, top_k=1)
        if result.ranking == "diffused" and not result.ranking_reason:
            return
        if time.monotonic() > deadline:
            raise SystemExit(f"the service's index has not read the links: {result.ranking}, {result.ranking_reason}")
        time.sleep(0.5)


# ---- queries -------------------------------------------------------------------------------------------


def sources(rows: list[tuple[str, str]], per_class: int | None) -> set[str]:
    """Every file, or the first `per_class` of each class in the set's order."""
    taken: dict[str, int] = defaultdict(int)
    chosen = set()
    for file, label in rows:
        if per_class is None or taken[label] < per_class:
            taken[label] += 1
            chosen.add(file)
    return chosen


def query_file(cut: IncompleteShape, file_format: str) -> tuple[bytes, str]:
    """The cut as the file an uploader would send: every piece, not cleaned (the service cleans)."""
    if file_format == "ply":
        return mesh_to_ply(cut.vertices, cut.faces), "query.ply"
    suffix = file_format.removesuffix("-float32")
    buffer = io.BytesIO()
    trimesh.Trimesh(cut.vertices, cut.faces, process=False).export(buffer, file_type=suffix)
    return buffer.getvalue(), f"query.{suffix}"


def first_hit(matches: list[Any], label: str, source_id: int) -> int:
    """1-based leave-one-out rank of the first match of class `label` (-1 when none is listed)."""
    ranked = [m for m in matches if m.shape_id != source_id]
    return next((rank for rank, m in enumerate(ranked, 1) if m.label == label), -1)


def top_classes(matches: list[Any], source_id: int, count: int = 5) -> tuple[str, ...]:
    """The classes of the first `count` matches, source dropped (the JSON's ``top5``)."""
    return tuple(m.label for m in matches if m.shape_id != source_id)[:count]


def first_tier(matches: list[Any], label: str, source_id: int, class_size: int) -> float:
    """Share of the first ``class_size - 1`` matches (source dropped) of class `label` (the evaluation's FT)."""
    tier = class_size - 1
    ranked = [m for m in matches if m.shape_id != source_id][:tier]
    return sum(m.label == label for m in ranked) / tier if tier else float("nan")


def partial_queries(
    client: Client, folder: Path, report: dict[str, Any], records: list[dict[str, Any]], ids: dict[str, int],
    labels: dict[str, str], file_format: str, top_k: int,
) -> Iterator[Paired]:
    """The JSON's partial queries of one source and kind, re-cut from their seeds and searched."""
    settings = report["settings"]
    first = records[0]
    seed = cut_seed(int(settings["seed"]), first["file"])
    if seed != first["cut_seed"]:
        raise SystemExit(f"{first['id']}: cut seed {seed} is not the JSON's {first['cut_seed']}")
    wanted = {int(r["strength"]): r for r in records}
    levels = incomplete_levels(load_mesh(folder / "meshes" / first["file"]), max(wanted), seed=seed,
                               style=PARTIAL_KINDS[first["kind"]], targets=settings["targets"],
                               n_holes=int(settings["n_holes"]))
    for strength, cut in enumerate(levels, 1):
        record = wanted.get(strength)
        if record is None:
            continue
        if abs(cut.missing_rate - record["missing_rate"]) > 1e-9:
            raise SystemExit(f"{record['id']}: re-cut missing rate {cut.missing_rate} is not the JSON's "
                             f"{record['missing_rate']} (another mesh, or another cut generator)")
        data, name = query_file(cut, file_format)
        result = client.search(data, top_k=top_k, filename=name)
        yield Paired(record["id"], record["file"], record["kind"], strength, int(record["rank"]["ours"]),
                     first_hit(result.matches, labels[record["file"]], ids[record["file"]]),
                     service_pieces=len([p for p in result.query.get("pieces") or [] if p.get("used")]) or None,
                     service_ranking=result.raw.get("ranking"))


def complete_query(
    client: Client, record: dict[str, Any], ids: dict[str, int], labels: dict[str, str], sizes: dict[str, int],
    top_k: int,
) -> Paired:
    shape_id = ids[record["file"]]
    result = client.similar(shape_id, top_k=top_k)
    label = labels[record["file"]]
    return Paired(record["id"], record["file"], "complete", 0, int(record["rank"]["ours"]),
                  first_hit(result.matches, label, shape_id), evaluation_ft=record["ft"]["ours"],
                  service_ft=first_tier(result.matches, label, shape_id, sizes[label]),
                  service_ranking=result.raw.get("ranking"))


# ---- the report ----------------------------------------------------------------------------------------


def summary(pairs: list[Paired]) -> list[dict[str, Any]]:
    """Per kind and strength (and all strengths of a kind): rates, identical ranks, discordant Top-3."""
    groups: dict[tuple[str, str], list[Paired]] = defaultdict(list)
    for pair in pairs:
        groups[(pair.kind, str(pair.strength))].append(pair)
        if pair.kind != "complete":
            groups[(pair.kind, "all")].append(pair)
    rows = []
    for (kind, strength), group in sorted(groups.items()):
        def top3(rank: int) -> bool:
            return 1 <= rank <= 3
        row = {
            "kind": kind, "strength": strength, "queries": len(group),
            "evaluation_top3": 100 * np.mean([top3(p.evaluation_rank) for p in group]),
            "service_top3": 100 * np.mean([top3(p.service_rank) for p in group]),
            "identical_ranks": sum(p.evaluation_rank == p.service_rank for p in group),
            "identical_top5": sum(p.evaluation_top5 == p.service_top5 for p in group),
            "evaluation_only": sum(top3(p.evaluation_rank) and not top3(p.service_rank) for p in group),
            "service_only": sum(top3(p.service_rank) and not top3(p.evaluation_rank) for p in group),
        }
        if kind == "complete":
            row["evaluation_ft"] = float(np.mean([p.evaluation_ft for p in group]))
            row["service_ft"] = float(np.mean([p.service_ft for p in group]))
        rows.append(row)
    return rows


def print_report(rows: list[dict[str, Any]], pairs: list[Paired], seconds: float) -> None:
    print("| kind | strength | queries | Top-3 evaluation | Top-3 service | identical first-hit ranks | "
          "identical top-5 classes | Top-3 only in the evaluation / only through the service | "
          "FT evaluation / service |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        ft = f"{row['evaluation_ft']:.3f} / {row['service_ft']:.3f}" if row["kind"] == "complete" else ""
        print(f"| {row['kind']} | {row['strength']} | {row['queries']} | {row['evaluation_top3']:.1f} | "
              f"{row['service_top3']:.1f} | {row['identical_ranks']} / {row['queries']} | "
            f"{row['identical_top5']} / {row['queries']} | "
              f"{row['evaluation_only']} / {row['service_only']} | {ft} |")
    differing = [p for p in pairs if not agree(p)]
    print(f"\n{len(differing)} of {len(pairs)} queries differ in first-hit rank or top-5 classes ({seconds:.0f} s)")
    for pair in differing:
        print(f"  {pair.id}: evaluation {pair.evaluation_rank} {list(pair.evaluation_top5)}, "
              f"service {pair.service_rank} {list(pair.service_top5)}")


def agree(pair: Paired) -> bool:
    return pair.evaluation_rank == pair.service_rank and pair.evaluation_top5 == pair.service_top5


# ---- main ----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="a labelled set: labels.csv (file,class) and meshes/")
    parser.add_argument("--evaluation", type=Path, required=True, help="the JSON of a `sparseshape evaluate run`")
    parser.add_argument("--per-class", type=int, default=None, help="query sources per class (default: the JSON's)")
    parser.add_argument("--kinds", default="cuts,holes,complete", help="comma-separated (default: all three)")
    parser.add_argument("--format", choices=FORMATS, default="ply", help="the partial queries' upload format")
    parser.add_argument("--api", default=None, help="a running service holding exactly the set (default: start one)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the temporary service")
    parser.add_argument("--concurrency", type=int, default=2, help="searches in flight at once")
    parser.add_argument("--out", type=Path, default=None, help="write the pairs and the summary as JSON")
    args = parser.parse_args(argv)

    report = json.loads(args.evaluation.read_text())
    rows = read_dataset(args.folder)
    labels = dict(rows)
    sizes: dict[str, int] = defaultdict(int)
    for _, label in rows:
        sizes[label] += 1
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = set(kinds) - {*PARTIAL_KINDS, "complete"} or set(kinds) - set(report["settings"]["kinds"])
    if unknown:
        parser.error(f"kinds {sorted(unknown)} are not in the JSON's {report['settings']['kinds']}")
    files = [file for file, _ in rows]
    chosen = sources(rows, args.per_class)
    records: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in report["queries"]:
        if record["kind"] in kinds and record["file"] in chosen:
            records[(record["file"], record["kind"])].append(record)
    top_k = len(rows)

    started = time.monotonic()
    params = report["params"]
    with ExitStack() as stack:
        url, env = (args.api, None) if args.api else stack.enter_context(
            temporary_service(params["preset"], int(params["max_iter"]), top_k, args.workers)
        )
        client = stack.enter_context(Client(url, timeout=600))
        ids = ingest(client, args.folder, rows, report["params_version"], timeout=60.0 * len(rows))
        probe = load_mesh(args.folder / "meshes" / files[0])
        wait_for_index(client, len(rows), (probe.vertices, probe.faces))
        if env is not None:  # (--api: run `sparseshape relink --all` on it first)
            relink_all(env)
            wait_for_links(client, (probe.vertices, probe.faces))
        print(f"{len(rows)} shapes ingested and indexed ({time.monotonic() - started:.0f} s)", file=sys.stderr)

        def run(item: tuple[tuple[str, str], list[dict[str, Any]]]) -> list[Paired]:
            (file, kind), group = item
            if kind == "complete":
                return [complete_query(client, group[0], ids, labels, sizes, top_k)]
            return list(partial_queries(client, args.folder, report, group, ids, labels, args.format, top_k))

        with ThreadPoolExecutor(max_workers=args.concurrency) as pool:
            pairs = [pair for group in pool.map(run, sorted(records.items())) for pair in group]
    rows_out = summary(pairs)
    print_report(rows_out, pairs, time.monotonic() - started)
    if args.out is not None:
        args.out.write_text(json.dumps({"evaluation": str(args.evaluation), "format": args.format,
                                        "summary": rows_out, "pairs": [p.__dict__ for p in pairs]}, indent=1))
    return 0 if all(agree(p) for p in pairs) else 1


if __name__ == "__main__":
    sys.exit(main())
