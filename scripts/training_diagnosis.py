"""Why does training not raise retrieval on the places it trains on? (issue 31's measurements)

Two reports, each printed as Markdown and written as JSON beside --out:

``batches``: per query of a training batch (every batch element is a TSAP query), how many of the
other elements are positives, split by what they share with the query (same folder = same sensor
and session; same session, other sensor; other session, same sensor; other session and sensor),
and how many are semi-positives and negatives. The sampler as training draws it (seeded).

    python scripts/training_diagnosis.py batches --data runs/demo/data --batch 32 --batch 128

``network``: one network (a checkpoint, or ``init:SEED`` = the initial weights of seed SEED with BN
statistics estimated on training scans) on one place of a split:
  - retrieval: mean AR@1 over the Table I cells, and what the wrong top-1s are (semi-positives
    with 0 < ov <= 0.5, or negatives with ov = 0);
  - train-mode vs eval-mode descriptors (BatchNorm batch statistics over mixed-sensor batches as
    in training, or single-sensor batches; dropout off): cosine to eval mode, and AR@1 with each;
  - collapse: effective rank of the place's descriptors; a ridge linear probe trained on two
    sessions and tested on the third, predicting the sensor and the place cell (a 40 m grid cell
    of the trajectory position), against the majority-class rate;
  - the loss on training batches: in-batch AP as TSAP computes it (positives against negatives)
    and with semi-positives counted as negatives (what the evaluation counts), the guided
    triplets' margins, and the gradient norm of each weighted term.

    python scripts/training_diagnosis.py network --data runs/demo/data --split train \\
        --place Campus --network runs/A/last.safetensors --network init:0 --out diag.json

``curves``: a metrics.csv column of several runs against the optimiser steps (a PNG):

    python scripts/training_diagnosis.py curves --run "recipe=runs/C" \\
        --run "running averages=runs/C:train_ar1_ema" --reference "Scan Context=0.606" --png c.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

RELATIONS = ("same_folder", "same_session_other_sensor", "other_session_same_sensor",
             "other_session_other_sensor")


def relation(a: str, b: str) -> str:
    """What two ``<Place><NN>-<Sensor>`` folders share (RELATIONS); "other_place" across places."""
    from helios_lpr.types import FolderName

    fa, fb = FolderName.parse(a), FolderName.parse(b)
    if fa.place != fb.place:
        return "other_place"
    if fa == fb:
        return "same_folder"
    if fa.session == fb.session:
        return "same_session_other_sensor"
    return "other_session_same_sensor" if fa.sensor == fb.sensor else "other_session_other_sensor"


def folder_of(pairs) -> np.ndarray:
    """(N,) folder name of every row of a PairIndex."""
    counts = np.diff(pairs.offsets)
    return np.repeat(np.asarray(pairs.names, dtype=object), counts)


def batch_composition(pairs, batch_size: int, seed: int, epochs: int) -> dict:
    """Mean count per query of positives by relation, semi-positives and negatives in a batch."""
    from helios_lpr.training.sampler import PairBatchSampler

    folders = folder_of(pairs)
    sampler = PairBatchSampler(pairs, batch_size, seed)
    sums: dict[str, float] = {}
    queries = 0
    for epoch in range(epochs):
        for batch in sampler.batches(epoch):
            idx = np.asarray(batch)
            ov = pairs.overlap_block(idx)
            np.fill_diagonal(ov, np.nan)
            for q in range(len(idx)):
                counts = {"positives": 0, "semi": 0, "negatives": 0, **dict.fromkeys(RELATIONS, 0)}
                for z in range(len(idx)):
                    if z == q:
                        continue
                    if ov[q, z] > pairs.positive_overlap:
                        counts["positives"] += 1
                        counts[relation(folders[idx[q]], folders[idx[z]])] += 1
                    elif ov[q, z] > pairs.negative_overlap:
                        counts["semi"] += 1
                    else:
                        counts["negatives"] += 1
                for key, value in counts.items():
                    sums[key] = sums.get(key, 0.0) + value
                queries += 1
    out = {key: value / queries for key, value in sums.items()}
    out.update(batch_size=batch_size, batches=sum(len(sampler.batches(e)) for e in range(epochs)),
               queries=queries)
    return out


def split_positives(pairs) -> dict:
    """Per scan of the split: positives by relation (what a batch holding the whole split has)."""
    folders = folder_of(pairs)
    sums = dict.fromkeys(RELATIONS, 0.0)
    semi = 0.0
    for i in range(len(pairs)):
        idx, _ = pairs.positives(i)
        for j in idx:
            sums[relation(folders[i], folders[j])] += 1
        semi += len(pairs.semi_positives(i)[0])
    n = len(pairs)
    return {**{k: v / n for k, v in sums.items()}, "semi": semi / n, "scans": n}


def cmd_batches(args: argparse.Namespace) -> dict:
    from helios_lpr.config import HeliosConfig
    from helios_lpr.overlap.mining import PairIndex
    from helios_lpr.training.dataset import cache_tuples, tuples_path

    config = HeliosConfig()
    train_root = args.data / "train"
    cache_tuples(train_root, config, progress=False)
    pairs = PairIndex.load(tuples_path(train_root, config.mining))
    report = {"split": split_positives(pairs), "batches": []}
    for b in args.batch:
        report["batches"].append(batch_composition(pairs, b, args.seed, args.epochs))
    lines = ["| batch | queries | positives | same folder | same session, other sensor | "
             "other session, same sensor | other session and sensor | semi | negatives |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in report["batches"]:
        lines.append(f"| {row['batch_size']} | {row['queries']} | {row['positives']:.2f} | "
                     + " | ".join(f"{row[k]:.2f}" for k in RELATIONS)
                     + f" | {row['semi']:.2f} | {row['negatives']:.2f} |")
    s = report["split"]
    lines.append(f"| whole split ({s['scans']} scans) | | {sum(s[k] for k in RELATIONS):.1f} | "
                 + " | ".join(f"{s[k]:.1f}" for k in RELATIONS) + f" | {s['semi']:.1f} | |")
    print("\n".join(lines))
    return report


# -- network ---------------------------------------------------------------------------------------


def load_network(spec: str, config, train_root: Path):
    from helios_lpr.training.bn_stats import untrained_reference
    from helios_lpr.training.checkpoint import load_model

    if spec.startswith("init:"):
        return untrained_reference(config, train_root, int(spec.split(":", 1)[1]))
    return load_model(Path(spec))


def _dropout_off(model: torch.nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.eval()


@torch.no_grad()
def describe_batches(model, scans: list[np.ndarray], batches: list[np.ndarray],
                     train_mode: bool) -> np.ndarray:
    """(N, D) descriptors, each batch of indices one forward pass; train_mode: BN batch
    statistics (running statistics restored afterwards), dropout off."""
    from helios_lpr.training.multistage import frozen_batchnorm_stats

    out = np.zeros((len(scans), model.descriptor_dim), np.float32)
    model.train(train_mode)
    _dropout_off(model)
    with frozen_batchnorm_stats(model):
        for idx in batches:
            d = model([torch.from_numpy(scans[i]) for i in idx]).float().numpy()
            out[idx] = d
    model.eval()
    return out


def ar1_and_misses(desc: np.ndarray, location, overlap, eval_cfg) -> dict:
    """Mean AR@1 over the Table I cells and what the wrong top-1 retrievals are."""
    from helios_lpr.evaluation import evaluate
    from helios_lpr.training.validation import mean_ar1

    per = {name: desc[location.slice_of(name)] for name in location.names}
    result = evaluate(per, overlap, location, eval_cfg)
    matrix = overlap.matrix.tocsr()
    semi = neg = wrong = total = 0
    for pair in result.pairs:
        o = pair.outcomes
        ask = o.has_true
        q0 = location.offsets[location.names.index(pair.query)]
        d0 = location.offsets[location.names.index(pair.database)]
        for qi, top, ok in zip(o.query_index[ask], o.top1_index[ask], o.top1_correct[ask],
                               strict=True):
            total += 1
            if ok:
                continue
            wrong += 1
            value = matrix[q0 + qi, d0 + top] if top >= 0 else 0.0
            semi += int(value > 0)
            neg += int(value <= 0)
    return {"mean_ar1": mean_ar1(result), "queries": total, "wrong_top1": wrong,
            "wrong_semi": semi, "wrong_negative": neg}


def effective_rank(desc: np.ndarray) -> float:
    """exp of the entropy of the normalised squared singular values of the centred descriptors."""
    x = desc - desc.mean(axis=0, keepdims=True)
    s = np.linalg.svd(x, compute_uv=False) ** 2
    p = s / s.sum()
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


def ridge_probe(x: np.ndarray, labels: np.ndarray, train: np.ndarray, lam: float = 1e-2) -> dict:
    """One-vs-all ridge regression classifier: accuracy on ~train, and the majority rate."""
    classes, y = np.unique(labels, return_inverse=True)
    targets = np.eye(len(classes))[y]
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
    z = (x - mu) / sd
    a = z[train]
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ targets[train])
    pred = (z[~train] @ w).argmax(1)
    test_y = y[~train]
    majority = np.bincount(test_y, minlength=len(classes)).max() / len(test_y)
    return {"accuracy": float((pred == test_y).mean()), "majority": float(majority),
            "classes": int(len(classes))}


def probes(desc: np.ndarray, location, cell_m: float = 40.0) -> dict:
    from helios_lpr.types import FolderName

    folders = [FolderName.parse(s.name) for s in location.sequences]
    counts = [len(s) for s in location.sequences]
    sensor = np.repeat([f.sensor for f in folders], counts)
    session = np.repeat([f.session for f in folders], counts)
    xy = np.concatenate([s.positions_m for s in location.sequences])
    cell = np.array([f"{a}_{b}" for a, b in np.floor(xy / cell_m).astype(int)])
    train = session != session.max()
    return {"sensor": ridge_probe(desc, sensor, train),
            "place_cell": ridge_probe(desc, cell, train), "cell_m": cell_m}


def loss_terms(model, pairs, scans_of, config, batches: list[list[int]]) -> dict:
    """Per training batch (no optimiser step): AP as TSAP computes it and with semis as negatives,
    each weighted term's gradient norm, and the guided triplets' active fractions."""
    from helios_lpr.losses import masks_from_overlap
    from helios_lpr.losses.guided_triplet import WEIGHTS, triplet_term
    from helios_lpr.losses.tsap import truncated_smooth_ap

    m = config.mining
    rows = []
    params = [p for p in model.parameters() if p.requires_grad]
    for batch in batches:
        masks = masks_from_overlap(pairs.overlap_block(np.asarray(batch)), batch,
                                   m.positive_overlap, m.negative_overlap)
        model.train()
        _dropout_off(model)
        emb = model([torch.from_numpy(scans_of(i)) for i in batch]).float()
        tsap, stats = truncated_smooth_ap(emb, masks.positive, masks.negative,
                                          config.loss.tsap_tau, config.loss.tsap_positives)
        _, strict = truncated_smooth_ap(emb.detach(), masks.positive, masks.negative | masks.semi,
                                        config.loss.tsap_tau, config.loss.tsap_positives)
        ps, n_ps = triplet_term(emb, masks, "ps", config.loss.margin_ps)
        sn, n_sn = triplet_term(emb, masks, "sn", config.loss.margin_sn)
        w = WEIGHTS[config.loss.weights]
        norms = {}
        for name, term in (("tsap", w[0] * tsap), ("ps", w[1] * ps), ("sn", w[2] * sn)):
            grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
            norms[name] = float(torch.sqrt(sum((g ** 2).sum() for g in grads if g is not None)))
        d = torch.cdist(emb, emb).detach()
        row = {"ap_tsap": stats["ap"], "ap_semi_as_negative": strict["ap"],
               "grad_tsap": norms["tsap"], "grad_ps": norms["ps"], "grad_sn": norms["sn"],
               "gt_ps": float(ps.detach()), "gt_sn": float(sn.detach()),
               "ps_triplets": n_ps, "sn_triplets": n_sn,
               "d_pos": float(d[masks.positive].mean()), "d_semi": float(d[masks.semi].mean()),
               "d_neg": float(d[masks.negative].mean())}
        rows.append(row)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def cmd_network(args: argparse.Namespace) -> dict:
    from helios_lpr.config import HeliosConfig, apply_overrides
    from helios_lpr.io import load_location
    from helios_lpr.overlap import load_overlap
    from helios_lpr.overlap.mining import PairIndex
    from helios_lpr.training.dataset import ScanStore, tuples_path
    from helios_lpr.training.sampler import PairBatchSampler

    config = apply_overrides(HeliosConfig(), args.set)
    root = args.data / args.split
    location = load_location(root, args.place)
    overlap = load_overlap(root / f"overlap_{args.place}.npz", location)
    paths = [str(p) for s in location.sequences for p in s.scan_paths]
    scans = ScanStore(Path(), paths, config.data.scale_m).load_many(range(len(paths)))
    rng = np.random.default_rng(args.seed)
    n = len(scans)
    eval_batches = [np.arange(i, min(i + 32, n)) for i in range(0, n, 32)]
    mixed = np.array_split(rng.permutation(n), max(1, n // 32))
    folder = np.repeat(np.arange(len(location.sequences)), [len(s) for s in location.sequences])
    single = [idx for f in range(len(location.sequences))
              for idx in np.array_split(np.flatnonzero(folder == f),
                                        max(1, int((folder == f).sum()) // 32))]
    train_root = args.data / "train"
    pairs = PairIndex.load(tuples_path(train_root, config.mining))
    store = ScanStore(train_root, pairs.scan_paths, config.data.scale_m)
    sampler = PairBatchSampler(pairs, args.loss_batch, args.seed)
    loss_batches = sampler.batches(0)[: args.loss_steps]
    report = {}
    for spec in args.network:
        model = load_network(spec, config, train_root)
        model.eval()
        base = describe_batches(model, scans, eval_batches, train_mode=False)
        row = {"eval_mode": ar1_and_misses(base, location, overlap, config.eval)}
        print(spec, "eval mode", row["eval_mode"], flush=True)
        for name, batches in (("train_mode_mixed", mixed), ("train_mode_single_sensor", single)):
            desc = describe_batches(model, scans, batches, train_mode=True)
            norms = np.linalg.norm(desc, axis=1) * np.linalg.norm(base, axis=1)
            cos = (desc * base).sum(1) / norms
            row[name] = {**ar1_and_misses(desc, location, overlap, config.eval),
                         "cosine_to_eval_mean": float(cos.mean()),
                         "cosine_to_eval_min": float(cos.min())}
        row["effective_rank"] = effective_rank(base)
        row["dim"] = int(base.shape[1])
        row["probes"] = probes(base, location)
        row["loss"] = loss_terms(model, pairs, lambda i: store.load(int(i)), config, loss_batches)
        report[spec] = row
        print(f"## {spec}\n{json.dumps(row, indent=1)}", flush=True)
    return report


def cmd_curves(args: argparse.Namespace) -> dict:
    """One panel per metric: the metric of every run (label=RUN or label=RUN:column) against the
    optimiser steps, with reference lines (name=value)."""
    import csv

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    report = {}
    for item in args.run:
        label, _, spec = item.partition("=")
        run, _, column = spec.partition(":")
        with (Path(run) / "metrics.csv").open() as handle:
            rows = list(csv.DictReader(handle))
        column = column or args.metric
        steps = np.cumsum([int(r["steps"]) for r in rows])
        keep = [i for i, r in enumerate(rows) if r.get(column) not in (None, "")]
        values = [float(rows[i][column]) for i in keep]
        ax.plot(steps[keep], values, "o-", ms=3, label=label)
        report[label] = {"steps": steps[keep].tolist(), column: values}
    for item in args.reference:
        name, _, value = item.partition("=")
        ax.axhline(float(value), ls="--", lw=1.0, color="grey")
        ax.annotate(name, (0.01, float(value)), xycoords=("axes fraction", "data"), fontsize=8,
                    va="bottom", color="dimgrey")
    ax.set(xlabel="optimiser step", ylabel="mean AR@1", title=args.title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(args.png, dpi=110)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("batches", help="batch composition of the training sampler")
    b.add_argument("--data", type=Path, required=True)
    b.add_argument("--batch", type=int, action="append", default=[])
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--epochs", type=int, default=1)
    b.add_argument("--out", type=Path)
    n = sub.add_parser("network", help="one or more networks on one place")
    n.add_argument("--data", type=Path, required=True)
    n.add_argument("--split", default="train")
    n.add_argument("--place", required=True)
    n.add_argument("--network", action="append", required=True,
                   help="a checkpoint, or init:SEED (repeatable)")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--loss-batch", type=int, default=32)
    n.add_argument("--loss-steps", type=int, default=4)
    n.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    n.add_argument("--out", type=Path)
    c = sub.add_parser("curves", help="a metric of several runs against the steps, as a PNG")
    c.add_argument("--run", action="append", required=True, metavar="LABEL=RUN[:COLUMN]")
    c.add_argument("--metric", default="train_ar1")
    c.add_argument("--reference", action="append", default=[], metavar="NAME=VALUE")
    c.add_argument("--title", default="training-place AR@1")
    c.add_argument("--png", type=Path, required=True)
    c.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.command == "batches" and not args.batch:
        args.batch = [32]
    commands = {"batches": cmd_batches, "network": cmd_network, "curves": cmd_curves}
    report = commands[args.command](args)
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
