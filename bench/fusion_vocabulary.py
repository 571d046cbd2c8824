"""Complete-shape retrieval, ours fused with HKS bag-of-features: does a vocabulary the library never saw do as well?

The evaluation's HKS-BoF learns its words from the library it ranks; the service ranks with the vocabulary shipped
in the package (`sparseshape.bof`, learned from procedural shapes), so that a ranking never depends on which shapes
arrived first. For each labelled folder this prints complete-shape NN / FT of ours, of HKS-BoF and of their fusion
(`sparseshape.ranking.fuse`, weight 0.5) under three vocabularies: the folder's own (as the evaluation), every
other folder's given, and the shipped one. Everything is read from the evaluation cache (run
``sparseshape evaluate FOLDER --preset robust`` first), so it takes seconds once the distance matrices are scored.

    python -m bench.fusion_vocabulary ../shared/data/sumner_poses ../shared/data/watertight07
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np

from sparseshape import PRESETS, score_many
from sparseshape.bof import load_vocabulary
from sparseshape.evaluation import baselines, metrics
from sparseshape.evaluation.cache import StageKeys
from sparseshape.evaluation.run import read_dataset
from sparseshape.evaluation.tasks import database_task
from sparseshape.ranking import fuse


def _described(folder: Path, cache: str) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
    params = PRESETS["robust"]
    keys = StageKeys.of(params)
    dictionaries, descriptors, hks, labels = [], [], [], []
    for file, label in read_dataset(folder):
        path = folder / "meshes" / file
        result = database_task(str(path), hashlib.sha256(path.read_bytes()).hexdigest(), params, keys, cache)
        if "error" in result:
            continue
        dictionaries.append(result["dictionary"])
        descriptors.append(result["descriptors"])
        hks.append(result["hks"])
        labels.append(label)
    stack = np.stack(dictionaries).astype(np.float32)
    ours = np.stack([score_many(stack, d, params.sparsity) for d in descriptors])
    return ours, hks, labels


def _nn_ft(distances: np.ndarray, labels: list[str]) -> tuple[float, float]:
    rankings = metrics.rank_labels(distances, labels, np.eye(len(labels), dtype=bool))
    measures = metrics.per_query_measures(metrics.relevance(rankings, labels))
    return float(np.mean(measures["nn"])), float(np.mean(measures["ft"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--cache", default=".eval-cache")
    args = parser.parse_args()
    sets = {folder.name: _described(folder, args.cache) for folder in args.folders}
    vocabularies = {f"{name}'s own": baselines.learn_vocabulary(hks, seed=0) for name, (_, hks, _) in sets.items()}
    vocabularies["shipped (procedural)"] = load_vocabulary()
    print("| set | vocabulary | ours NN / FT | HKS-BoF NN / FT | fused NN / FT |")
    print("|---|---|---|---|---|")
    for name, (ours, hks, labels) in sets.items():
        nn, ft = _nn_ft(ours, labels)
        raw = f"{nn:.3f} / {ft:.3f}"
        for vocabulary_name, vocabulary in vocabularies.items():
            words = baselines.Vocabulary(np.asarray(vocabulary.words), float(vocabulary.sigma))
            histograms = np.stack([baselines.bag_of_features(h, words) for h in hks])
            bof = baselines.l1_distances(histograms, histograms)
            fused = np.stack([fuse(row, bof[i], 0.5, exclude=i) for i, row in enumerate(ours)])
            (bof_nn, bof_ft), (fused_nn, fused_ft) = _nn_ft(bof, labels), _nn_ft(fused, labels)
            cells = [name, vocabulary_name, raw, f"{bof_nn:.3f} / {bof_ft:.3f}", f"{fused_nn:.3f} / {fused_ft:.3f}"]
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
