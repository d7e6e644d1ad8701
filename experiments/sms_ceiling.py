"""Where the demo chairs' Semantic Matching Score is lost, and how much a better fit could win back (issue 9).

python -m experiments.sms_ceiling [--checkpoint CKPT] [--steps 1500] [--pair-steps 1000] [--work DIR]

1. Trains the `light` preset on the demo chairs (experiments/ablate_train.py's data and run; skipped with
   --checkpoint), then scores the SMS exactly as `shapeflow run demo` does (200 random pairs, 4,096
   points each, seed 0) and splits the pairs by the generator's parameters: leg style (four legs vs a
   pedestal) the same or not, and how many of the two chairs have arms.
2. The two label conflicts behind the hard groups, as label confusions (share of a part's points matched
   to another part), in the original space and the canonical one.
3. A ceiling test: for one pair of each group, a deformation space trained on those two shapes alone (the
   same preset, no other shape to compromise with) against the collection's space on the same pair. If
   fitting the pair alone does not raise its SMS, the collection model is not what limits it.

Writes experiments/results/sms_ceiling.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.ablate_train import preset_checkpoint
from experiments.common import experiment_parser, load_collection, machine, parse, scratch, today

SEAT, BACK, LEG, ARM = 0, 1, 2, 3  # LABEL_NAMES["chair"]


def chair_params(ids: list[str]) -> dict[str, dict]:
    from pipeline.shapes.procedural import generate_shape

    return {s: generate_shape("chair", int(s.split("_")[1]), 0).metadata["params"] for s in ids}


def pair_group(a: dict, b: dict) -> str:
    legs = "legs same" if a["leg_style"] == b["leg_style"] else "legs differ"
    return f"{legs}, arms on {int(a['has_arms']) + int(b['has_arms'])}"


def canonical_points(model, latents, shapes, ids, n_points=4096, seed=0):
    """The SMS's own subsets (sms_table's draw: one rng over the sorted ids) and their canonical images."""
    from shapeflow_model import deform_many

    rng = np.random.default_rng(seed)
    pts, lab = {}, {}
    for s in ids:
        keep = np.sort(rng.choice(len(shapes[s]["points"]), size=n_points, replace=False))
        pts[s], lab[s] = shapes[s]["points"][keep], shapes[s]["labels"][keep]
    canon = dict(zip(ids, deform_many(model, [pts[s] for s in ids], [latents[s] for s in ids], "to_hub"), strict=True))
    return pts, canon, lab


def match_counts(space: dict, labels: dict, sources: list[str], targets: list[str]) -> np.ndarray:
    """4 x 4 counts of (source label, label of the nearest target point), over all source x target pairs."""
    from scipy.spatial import cKDTree

    m = np.zeros((4, 4))
    for a in sources:
        for b in targets:
            idx = cKDTree(space[b]).query(space[a])[1]
            np.add.at(m, (labels[a], labels[b][idx]), 1)
    return m


def confusion(counts: np.ndarray) -> np.ndarray:
    """Each source label's row as shares of its points."""
    return counts / np.maximum(counts.sum(1, keepdims=True), 1)


def main(argv=None) -> None:
    import torch

    from pipeline.correspondence import semantic_matching_score, sms_table
    from shapeflow_model import FlowConfig, TrainConfig, load_model, train_deformation_space

    ap = experiment_parser(__doc__, "sms_ceiling.md")
    ap.add_argument("--checkpoint", type=Path, help="a preset checkpoint on the demo chairs (default: train one)")
    ap.add_argument("--steps", type=int, default=1500, help="training steps of the collection's space")
    ap.add_argument("--pair-steps", type=int, default=1000, help="training steps of each two-shape space")
    args = parse(ap, argv)
    torch.set_num_threads(1)
    shapes = load_collection("chairs")
    ids = sorted(shapes)
    ckpt = args.checkpoint
    if ckpt is None:
        ckpt = preset_checkpoint(args.steps)
    model, lat, info = load_model(ckpt, "cpu")
    latents = {s: lat[s].numpy() for s in ids}
    params = chair_params(ids)
    lines = [
        "# Where the demo chairs' SMS is lost (issue 9)",
        "",
        f"Written by `python -m experiments.sms_ceiling --steps {args.steps} --pair-steps {args.pair_steps}` on "
        f"{machine()}, {today()}. The collection's space: the "
        f"`light` preset ({ckpt if args.checkpoint else f'{args.steps} steps'}) on the 40 demo chairs (seed 0), "
        "scored as `shapeflow run demo` scores it (200 random pairs, 4,096 labelled points each, seed 0).",
        "",
    ]

    # 1. The SMS by pair group.
    from shapeflow_model import deform_many

    full = deform_many(model, [shapes[s]["points"] for s in ids], [latents[s] for s in ids], "to_hub")
    canon_all = dict(zip(ids, full, strict=True))
    table = sms_table(
        {s: (shapes[s]["points"], canon_all[s], shapes[s]["labels"]) for s in ids}, 200, seed=0, n_points=4096
    )
    groups: dict[str, list[tuple[float, float]]] = {}
    for r in table["pairs"]:
        g = pair_group(params[r["i"]], params[r["j"]])
        groups.setdefault(g, []).append((r["canonical"], r["baseline"]))
    lines += [
        "## 1. SMS by pair group",
        "",
        "| pairs | n | SMS original space | SMS canonical | gain |",
        "|---|---:|---:|---:|---:|",
    ]
    for g in sorted(groups):
        v = np.array(groups[g])
        lines.append(
            f"| {g} | {len(v)} | {v[:, 1].mean():.3f} | {v[:, 0].mean():.3f} | {v[:, 0].mean() - v[:, 1].mean():+.3f} |"
        )
    c, b = table["canonical"]["mean"], table["baseline"]["mean"]
    lines += [f"| **all** | {table['canonical']['n']} | {b:.3f} | {c:.3f} | **{c - b:+.3f}** |", ""]

    # 2. The two conflicts, as confusions.
    pts, canon, lab = canonical_points(model, latents, shapes, ids)
    four = [s for s in ids if params[s]["leg_style"] == "four" and not params[s]["has_arms"]][:10]
    pedestal = [s for s in ids if params[s]["leg_style"] == "pedestal" and not params[s]["has_arms"]][:10]
    armed = [s for s in ids if params[s]["has_arms"]][:8]
    plain = [s for s in ids if not params[s]["has_arms"]][:12]
    arm_share = np.mean([(lab[s] == ARM).mean() for s in armed])
    rows = []
    for space_name, space in (("original", pts), ("canonical", canon)):
        f2p = confusion(match_counts(space, lab, four, pedestal))
        p2f = confusion(match_counts(space, lab, pedestal, four))
        p2a = confusion(match_counts(space, lab, plain, armed))
        # Labels matched, over all points of the armed chairs (at most 1 - the arm share: arms find no arm).
        a2p = match_counts(space, lab, armed, plain)
        rows.append(
            f"| {space_name} | {f2p[SEAT, LEG]:.3f} | {p2f[LEG, SEAT]:.3f} | {p2a[SEAT, ARM]:.3f} | "
            f"{np.trace(a2p) / a2p.sum():.3f} (at most {1 - arm_share:.3f}) |"
        )
    lines += [
        "## 2. The label conflicts of the hard groups",
        "",
        f"Four-legged vs pedestal chairs without arms ({len(four)} x {len(pedestal)} pairs); chairs with arms vs "
        f"without ({len(armed)} x {len(plain)}; arms are {arm_share:.1%} of an armed chair's points). Each cell: "
        "the share of the first part's points whose nearest neighbour on the other chair carries the second label; "
        "the last column: the share of all the armed chairs' points matched to their own label.",
        "",
        "| space | four-legged seat -> pedestal leg | pedestal leg -> four-legged seat | armless seat -> arm | "
        "armed chair's points matched to their own label on an armless one |",
        "|---|---:|---:|---:|---:|",
        *rows,
        "",
    ]

    # 3. Ceiling: each pair trained alone.
    want = [
        "legs differ, arms on 0",
        "legs differ, arms on 0",
        "legs differ, arms on 1",
        "legs same, arms on 1",
        "legs same, arms on 1",
        "legs same, arms on 0",
    ]
    rng, chosen = np.random.default_rng(7), []
    train_ids = list(info.train_ids)
    while want:
        a, b = (str(s) for s in rng.choice(train_ids, 2, replace=False))
        g = pair_group(params[a], params[b])
        if g in want:
            want.remove(g)
            chosen.append((a, b, g))
    lines += [
        "## 3. Is the collection's space what limits them? Each pair trained alone",
        "",
        f"The same preset, {args.pair_steps} steps of 4 pairs x 512 points on the two shapes alone (no held-out "
        "split), against the collection's space on the same pair (training shapes both).",
        "",
        "| pair | group | SMS original space | collection's space | the pair's own space | its loss, last 50 steps |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for a, b, g in chosen:
        cfg = TrainConfig.preset(
            "light", steps=args.pair_steps, val_fraction=0.0, val_every=0, checkpoint_every=10**6, batch_pairs=4
        )
        with scratch(f"pair-{a}-{b}") as tmp:
            res = train_deformation_space(
                {a: shapes[a]["points"], b: shapes[b]["points"]},
                cfg,
                FlowConfig.preset("light"),
                tmp,
                resume=False,
            )
            m2, l2, _ = load_model(res.last_checkpoint, "cpu")
            pair_pts, pair_canon, pair_lab = canonical_points(m2, {s: l2[s].numpy() for s in (a, b)}, shapes, [a, b])
        # The pair's own subsets: the same 4,096 points in the three spaces.
        pa, pb, la, lb = pair_pts[a], pair_pts[b], pair_lab[a], pair_lab[b]
        _, coll, _ = canonical_points(model, latents, shapes, [a, b])
        orig = semantic_matching_score(la, pa, lb, pb)
        col = semantic_matching_score(la, coll[a], lb, coll[b])
        own = semantic_matching_score(la, pair_canon[a], lb, pair_canon[b])
        loss = float(np.mean(res.loss_history[-50:]))
        lines.append(f"| {a} - {b} | {g} | {orig:.3f} | {col:.3f} | {own:.3f} | {loss:.4f} |")
        print(lines[-1], flush=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
