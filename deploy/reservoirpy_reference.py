#!/usr/bin/env python3
"""The ReservoirPy reference for `deploy/reproduce`: the same rows, on the same data, with
ReservoirPy's reservoir in place of ours.

`reproduce run` writes, for each row compared, DIR/reference/<id>.json: the normalised
block inputs (the downsampler's block means), the labels, the folds, the λ grid and the reservoir
hyper-parameters. This script builds ReservoirPy reservoirs with those hyper-parameters (n_r
neurons in pools of leak rates, W ~ N(0, 1) at spectral radius 0.9, W_in and the bias in {-s, 0, +s}
with probabilities .15/.7/.15, dense W), runs them over the same inputs, and applies the same
protocol: contiguous folds; for each test fold λ and the labelling (Fisher, eq. 5, or plain ±1)
picked on the next fold by training on the rest; ridge with an unregularised bias; winner-take-all
("none" when every output is negative, events only); predictions upsampled to raw frames and
scored against every raw frame. One difference is ReservoirPy's own and is kept: it leaks outside
the tanh, x <- (1-a)x + a tanh(W x + W_in u + b), where the paper (and echoloc) leak inside it,
x <- tanh((1-a)x + a(W x + W_in u + b)). So each row is run twice: with ReservoirPy's Reservoir
node ("<id>"), and with the same ReservoirPy-made weights stepped by the paper's equation in
numpy ("<id>@paper-equation"), which tells the library's equation apart from everything else.

    python3 deploy/reservoirpy_reference.py DIR        # writes DIR/reference/results.json

Every reservoir of every row is a task for a pool of one process per core; run it with
OPENBLAS_NUM_THREADS=1 (deploy/reproduce does).
"""
import functools
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np
import reservoirpy
from reservoirpy.mat_gen import bernoulli, normal
from reservoirpy.nodes import Reservoir


def fisher_targets(labels, classes):
    """±1 targets, each column rescaled to sum to 0 (eq. 5)."""
    y = np.where(labels[:, None] == np.arange(classes)[None, :], 1.0, -1.0)
    pos = (y > 0).sum(0)
    neg = (y < 0).sum(0)
    total = pos + neg
    ok = (pos > 0) & (neg > 0)
    scaled = np.where(y > 0, total / np.maximum(pos, 1), -total / np.maximum(neg, 1))
    return np.where(ok[None, :], scaled, y)


def targets(labels, classes, fisher):
    if fisher:
        return fisher_targets(labels, classes)
    return np.where(labels[:, None] == np.arange(classes)[None, :], 1.0, -1.0)


def ridge(gram, xty, lam):
    """Ridge from X'X and X'Y, the bias (the last weight) unregularised, as echoloc's readout."""
    g = gram.copy()
    g[np.diag_indices_from(g)[0][:-1], np.diag_indices_from(g)[1][:-1]] += lam
    return np.linalg.solve(g, xty)


def winners(scores, allow_none):
    w = scores.argmax(1)
    if allow_none:
        w = np.where(scores.max(1) < 0, -1, w)
    return w


def raw_accuracy(pred_blocks, raw_labels, d_t, blocks):
    """Fraction of raw frames right: each block's prediction stands for its d_t raw frames."""
    raw = raw_labels.reshape(-1, d_t)[blocks]
    return float((raw == pred_blocks[:, None]).sum()), raw.size


def evaluate(ex, states):
    labels = np.asarray(ex["block_labels"])
    raw = np.asarray(ex["raw_labels"])
    d_t, k, classes = ex["d_t"], ex["folds"], ex["classes"]
    allow_none = ex["allow_none"]
    n = len(labels)
    bounds = [f * n // k for f in range(k + 1)]
    fold = np.zeros(n, dtype=int)
    for f in range(k):
        fold[bounds[f]:bounds[f + 1]] = f
    x = np.hstack([states, np.ones((n, 1))])
    cands = {"fisher": [True], "plain": [False], "validated": [True, False]}[ex["labels"]]
    test_right = test_total = train_right = train_total = 0.0
    for f in range(k):
        v = (f + 1) % k
        inner = (fold != f) & (fold != v)
        xi = x[inner]
        gram = xi.T @ xi
        vb = np.where(fold == v)[0]
        # One factorisation per λ solves every labelling's targets (stacked), then the choice
        # goes through the candidates in their order: labelling, then λ ascending.
        xtys = [xi.T @ targets(labels[inner], classes, fi) for fi in cands]
        accuracy = {}
        for lam in ex["lambdas"]:
            try:
                ws = ridge(gram, np.hstack(xtys), lam)
            except np.linalg.LinAlgError:
                continue
            for i, fi in enumerate(cands):
                w = np.ascontiguousarray(ws[:, i * classes:(i + 1) * classes])
                right, total = raw_accuracy(winners(x[vb] @ w, allow_none), raw, d_t, vb)
                accuracy[fi, lam] = right / total
        best = None
        for fi in cands:
            for lam in ex["lambdas"]:
                acc = accuracy.get((fi, lam))
                if acc is not None and (best is None or acc >= best[0]):  # ties: the later (larger λ)
                    best = (acc, fi, lam)
        _, fi, lam = best
        train = fold != f
        xt = x[train]
        w = ridge(xt.T @ xt, xt.T @ targets(labels[train], classes, fi), lam)
        tb, trb = np.where(fold == f)[0], np.where(train)[0]
        r, t = raw_accuracy(winners(x[tb] @ w, allow_none), raw, d_t, tb)
        test_right, test_total = test_right + r, test_total + t
        r, t = raw_accuracy(winners(x[trb] @ w, allow_none), raw, d_t, trb)
        train_right, train_total = train_right + r, train_total + t
    return train_right / train_total, test_right / test_total


def reservoir(ex, seed):
    n, d = ex["neurons"], len(ex["inputs"][0][0])
    lr = np.concatenate(
        [np.full(len(p), a) for p, a in zip(np.array_split(np.arange(n), len(ex["leak_rates"])), ex["leak_rates"])]
    )
    w = normal(n, n, connectivity=1.0, sr=ex["spectral_radius"], seed=seed)
    w = w.toarray() if hasattr(w, "toarray") else np.asarray(w)
    win = bernoulli(n, d, connectivity=0.3, input_scaling=ex["input_scaling"], seed=seed + 1_000_003)
    win = win.toarray() if hasattr(win, "toarray") else np.asarray(win)
    b = bernoulli(n, 1, connectivity=0.3, input_scaling=ex["bias_scaling"], seed=seed + 2_000_003)
    b = (b.toarray() if hasattr(b, "toarray") else np.asarray(b)).reshape(n)
    return Reservoir(units=n, lr=lr, W=w, Win=win, bias=b, input_dim=d), (lr, w, win, b)


def paper_run(weights, seg):
    """The paper's eq. 3 with the given weights, from x = 0."""
    lr, w, win, b = weights
    x = np.zeros(len(lr))
    out = np.empty((len(seg), len(lr)))
    for t, u in enumerate(seg):
        x = np.tanh((1 - lr) * x + lr * (w @ x + win @ u + b))
        out[t] = x
    return out


@functools.lru_cache(maxsize=1)
def load(path):
    return json.loads(Path(path).read_text())


def run_reservoir(task):
    """Reservoir r of one exported row: its (train, test) with ReservoirPy's node and with the
    paper's equation."""
    path, r = task
    ex = load(path)
    res, weights = reservoir(ex, ex["seed"] + r)
    node, paper = [], []
    for seg in ex["inputs"]:
        seg = np.asarray(seg, dtype=np.float64)
        if res.initialized:  # each recording starts from x = 0
            res.reset()
        node.append(np.asarray(res.run(seg)))
        paper.append(paper_run(weights, seg))
    node_scores = evaluate(ex, np.vstack(node))
    paper_scores = evaluate(ex, np.vstack(paper))
    print(
        f"  {ex['id']}: reservoir {r + 1}/{ex['reservoirs']}: test {100 * node_scores[1]:.1f} % "
        f"(paper's equation {100 * paper_scores[1]:.1f} %)",
        file=sys.stderr,
        flush=True,
    )
    return node_scores, paper_scores


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    folder = Path(sys.argv[1]) / "reference"
    exports = sorted(str(p) for p in folder.glob("*.json") if p.name != "results.json")
    if not exports:
        sys.exit(f"reservoirpy_reference: no exports in {folder} (run `reproduce run` first)")
    t0 = time.perf_counter()
    # Every (row, reservoir) is a task, on as many processes as cores: a reservoir's numbers do
    # not depend on which process runs it (run with OPENBLAS_NUM_THREADS=1, so that the
    # processes do not share the cores twice).
    tasks = [(path, r) for path in exports for r in range(load(path)["reservoirs"])]
    with multiprocessing.Pool(os.cpu_count() or 1) as pool:
        done = pool.map(run_reservoir, tasks, chunksize=1)
    seconds = time.perf_counter() - t0
    rows = {}
    ms = lambda v: {"mean": float(np.mean(v)), "std": float(np.std(v))}
    for path in exports:
        ex = load(path)
        mine = [d for (p, _), d in zip(tasks, done) if p == path]
        for key, scores in ((ex["id"], [m[0] for m in mine]), (ex["id"] + "@paper-equation", [m[1] for m in mine])):
            rows[key] = {
                "train": ms([s[0] for s in scores]),
                "test": ms([s[1] for s in scores]),
                "reservoirs": ex["reservoirs"],
                "seconds": seconds,
            }
        node, paper = rows[ex["id"]]["test"], rows[ex["id"] + "@paper-equation"]["test"]
        print(
            f"{ex['id']:<20} reservoirpy test {100 * node['mean']:.1f} ± {100 * node['std']:.1f} %, "
            f"its weights with the paper's equation {100 * paper['mean']:.1f} %, "
            f"echoloc {100 * ex['ours_test']['mean']:.1f} ± {100 * ex['ours_test']['std']:.1f} %"
        )
    out = {
        "versions": {
            "reservoirpy": reservoirpy.__version__,
            "numpy": np.__version__,
            "python": sys.version.split()[0],
        },
        "rows": rows,
    }
    (folder / "results.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {folder / 'results.json'} ({len(tasks)} reservoirs in {seconds:.0f} s)")


if __name__ == "__main__":
    main()
