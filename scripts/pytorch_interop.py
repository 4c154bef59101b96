"""Checks that tgraph checkpoints and PyTorch's official T-Graph head module interoperate.

Subcommands:

``check --checkpoint CKPT --input IN --pred PRED``
    Loads a tgraph checkpoint into the official module structure with
    ``load_state_dict(strict=True)``, loads its AdamW state into ``torch.optim.AdamW``, runs
    the module in float64 and float32 on the batch of IN (replay-input format, see
    ``tests/fixtures/README.md``), and compares with PRED, what
    ``tgraph predict --checkpoint CKPT --input IN --output PRED`` wrote. Prints the largest
    absolute and relative errors; exits 1 when either exceeds ``--tol`` (default 1e-4) times
    the largest |pred|, 2 when a file is malformed.

``export --out OFFICIAL.safetensors --feature-dim D [--hidden1 H1] [--hidden2 H2] [--seed S]``
    Saves the ``state_dict`` of a head (a fresh one, or one taken from a PyTorch checkpoint
    with ``--from FILE [--prefix PREFIX]``) with ``safetensors.torch.save_file``, the way a user
    hands a PyTorch-trained head to tgraph.

``selftest``
    Fakes tgraph checkpoints and predictions from PyTorch and checks that ``check`` accepts
    the right ones and rejects broken ones (wrong keys, wrong pair order, missing e3, ...).

A tgraph checkpoint (``tgraph-checkpoint-v1``) is a safetensors file holding

* the head's parameters under the official names (``embed_feature.weight``, ...,
  ``decode.1.bias``), float32, PyTorch shapes (weight ``[out, in]``, bias ``[out]``);
* the AdamW moments ``optimizer.exp_avg.<name>`` and ``optimizer.exp_avg_sq.<name>``, float32,
  shaped like ``<name>``;
* metadata ``format`` = ``tgraph-checkpoint-v1``, ``step`` (AdamW steps taken, an integer
  string) and ``config``, a JSON object with at least ``feature_dim``, ``hidden1``,
  ``hidden2``, ``repr`` and ``negative_slope``.

A prediction file holds ``pred``, float32 ``[R, 3]``, rows in the official pair order (pair-t:
rows ``2p`` and ``2p+1`` are t_ki and t_kj including the ``+ e3``).

Requirements: a CPU build of PyTorch >= 2.0 with the ``safetensors`` and ``numpy`` packages.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from typing import Dict, List, Optional

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from tgraph_reference import (  # noqa: E402
    PARAM_NAMES,
    REPRS,
    TGraphHead,
    check_offsets,
    head_sizes,
    predict,
    read_safetensors,
    rows_of_sequences,
    write_safetensors,
)

FORMAT = "tgraph-checkpoint-v1"
OPT_PREFIX = "optimizer."
CONFIG_KEYS = ("feature_dim", "hidden1", "hidden2", "repr", "negative_slope")


class Malformed(RuntimeError):
    """A file does not follow the format (exit status 2)."""


# ---------------------------------------------------------------------------------------------
# check
# ---------------------------------------------------------------------------------------------

def load_checkpoint(path: str):
    """(head module, config dict, step, optimizer moments) of a tgraph checkpoint."""
    tensors, meta = read_safetensors(path)
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise Malformed(f"{path}: metadata format is {fmt!r}, expected {FORMAT!r}")
    try:
        step = int(meta["step"])
        config = json.loads(meta["config"])
    except KeyError as err:
        raise Malformed(f"{path}: metadata has no {err.args[0]!r}") from None
    except ValueError as err:
        raise Malformed(f"{path}: bad step or config metadata: {err}") from None
    missing = [k for k in CONFIG_KEYS if k not in config]
    if missing:
        raise Malformed(f"{path}: config lacks {missing}")
    if config["repr"] not in REPRS:
        raise Malformed(f"{path}: config repr {config['repr']!r} is not one of {REPRS}")

    params = {k: v for k, v in tensors.items() if not k.startswith(OPT_PREFIX)}
    for k, v in params.items():
        if v.dtype != torch.float32:
            raise Malformed(f"{path}: {k} is {v.dtype}, expected float32")
    if "embed_feature.weight" not in params or "block1.3.weight" not in params:
        raise Malformed(f"{path}: no embed_feature.weight / block1.3.weight; tensors: {sorted(params)}")
    d, h1, h2 = head_sizes(params)
    inferred = {"feature_dim": d, "hidden1": h1, "hidden2": h2}
    for k, v in inferred.items():
        if int(config[k]) != v:
            raise Malformed(f"{path}: config {k} = {config[k]} but the tensors say {v}")
    slope = float(config["negative_slope"])
    head = TGraphHead(d, h1, h2, slope)
    try:
        head.load_state_dict(params, strict=True)
    except RuntimeError as err:
        raise Malformed(f"{path}: does not load into the official module:\n{err}") from None

    moments: Dict[str, Dict[str, torch.Tensor]] = {}
    expected_opt = set()
    for name in PARAM_NAMES:
        moments[name] = {}
        for kind in ("exp_avg", "exp_avg_sq"):
            key = f"{OPT_PREFIX}{kind}.{name}"
            expected_opt.add(key)
            if key not in tensors:
                raise Malformed(f"{path}: missing optimizer state {key}")
            t = tensors[key]
            if t.dtype != torch.float32 or t.shape != params[name].shape:
                raise Malformed(f"{path}: {key} is {t.dtype} {list(t.shape)}, "
                                f"expected float32 {list(params[name].shape)}")
            if not bool(torch.isfinite(t).all()):
                raise Malformed(f"{path}: {key} is not finite")
            if kind == "exp_avg_sq" and bool((t < 0).any()):
                raise Malformed(f"{path}: {key} has negative entries")
            moments[name][kind] = t
    extra = sorted(k for k in tensors if k.startswith(OPT_PREFIX) and k not in expected_opt)
    if extra:
        raise Malformed(f"{path}: unknown optimizer tensors {extra}")
    if step < 0:
        raise Malformed(f"{path}: step {step} < 0")
    return head, config, step, moments


def adamw_from_checkpoint(head: TGraphHead, step: int, moments, config: dict) -> torch.optim.AdamW:
    """A torch AdamW over the head holding the checkpoint's moments (so training can resume)."""
    opt = torch.optim.AdamW(head.parameters(), lr=float(config.get("lr", 1e-3)),
                            weight_decay=float(config.get("weight_decay", 0.01)))
    state = opt.state_dict()
    index = {name: i for i, (name, _) in enumerate(head.named_parameters())}
    state["state"] = {
        index[name]: {"step": torch.tensor(float(step)),
                      "exp_avg": moments[name]["exp_avg"].clone(),
                      "exp_avg_sq": moments[name]["exp_avg_sq"].clone()}
        for name in PARAM_NAMES
    } if step > 0 else {}
    opt.load_state_dict(state)
    return opt


def load_input(path: str, feature_dim: int):
    tensors, meta = read_safetensors(path)
    if "features" not in tensors or "offsets" not in tensors:
        raise Malformed(f"{path}: needs 'features' and 'offsets' tensors")
    feats, offs = tensors["features"], tensors["offsets"]
    if feats.dtype != torch.float32 or feats.dim() != 2:
        raise Malformed(f"{path}: features must be float32 [N, D], got {feats.dtype} {list(feats.shape)}")
    if feats.shape[1] != feature_dim:
        raise Malformed(f"{path}: features have D = {feats.shape[1]}, the checkpoint {feature_dim}")
    if offs.dtype != torch.int64 or offs.dim() != 1:
        raise Malformed(f"{path}: offsets must be int64 [B+1], got {offs.dtype} {list(offs.shape)}")
    try:
        offsets = check_offsets(offs.tolist(), feats.shape[0])
    except ValueError as err:
        raise Malformed(f"{path}: {err}") from None
    return feats, offsets, meta


def compare_pred(pred: torch.Tensor, ref: torch.Tensor) -> Dict[str, float]:
    diff = (pred.double() - ref.double()).abs()
    scale = ref.double().abs().max().item()
    max_abs = diff.max().item() if diff.numel() else 0.0
    row = int(diff.max(dim=1).values.argmax()) if diff.numel() else -1
    return {"max_abs": max_abs, "rel": max_abs / scale if scale > 0 else max_abs,
            "scale": scale, "worst_row": row}


def cmd_check(args) -> int:
    head, config, step, moments = load_checkpoint(args.checkpoint)
    adamw_from_checkpoint(head, step, moments, config)
    d, h1, h2 = head_sizes(head.state_dict())
    feats, offsets, in_meta = load_input(args.input, d)
    # The checkpoint states its representation; a --repr or an input that says otherwise is
    # a mistake to report, not to follow (as `tgraph predict` does).
    repr_ = config["repr"]
    if args.repr and args.repr != repr_:
        raise Malformed(f"--repr {args.repr} contradicts {args.checkpoint}, which was trained as {repr_}")
    if in_meta.get("repr") and in_meta["repr"] != repr_:
        raise Malformed(f"{args.input} says repr {in_meta['repr']!r}, but {args.checkpoint} was trained as {repr_!r}")

    pred_tensors, _ = read_safetensors(args.pred)
    if "pred" not in pred_tensors:
        raise Malformed(f"{args.pred}: no 'pred' tensor (has {sorted(pred_tensors)})")
    pred = pred_tensors["pred"]
    rows = sum(rows_of_sequences(offsets, repr_))
    if pred.dtype != torch.float32 or list(pred.shape) != [rows, 3]:
        raise Malformed(f"{args.pred}: pred is {pred.dtype} {list(pred.shape)}, expected float32 [{rows}, 3]")
    if not bool(torch.isfinite(pred).all()):
        print("FAIL: pred has non-finite values")
        return 1

    with torch.no_grad():
        ref64 = predict(head.double(), feats.double(), offsets, repr_)
        ref32 = predict(head.float(), feats, offsets, repr_)
    e64, e32 = compare_pred(pred, ref64), compare_pred(pred, ref32)
    gap = compare_pred(ref32, ref64)
    print(f"checkpoint: {args.checkpoint}: step {step}, D={d} H1={h1} H2={h2}, "
          f"slope {float(config['negative_slope'])!r}, {repr_}; loads strict, AdamW state ok")
    print(f"batch: {len(offsets) - 1} sequences, {feats.shape[0]} cameras, {rows} rows; max |pred| {e64['scale']:.4g}")
    print(f"vs torch float64: max abs {e64['max_abs']:.3e}, rel {e64['rel']:.3e} (worst row {e64['worst_row']})")
    print(f"vs torch float32: max abs {e32['max_abs']:.3e}, rel {e32['rel']:.3e}")
    print(f"(torch float32 vs float64: rel {gap['rel']:.3e})")
    worst = max(e64["rel"], e32["rel"])
    if not worst <= args.tol:
        print(f"FAIL: relative error {worst:.3e} > {args.tol:g}")
        return 1
    print(f"OK: within {args.tol:g} of max |pred|")
    return 0


# ---------------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------------

def load_torch_state(path: str, prefix: str) -> Dict[str, torch.Tensor]:
    """The head's tensors from a PyTorch checkpoint (.pt/.pth via torch.load, or .safetensors)."""
    if path.endswith(".safetensors"):
        obj, _ = read_safetensors(path)
    else:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict):
        raise Malformed(f"{path}: not a state dict")
    state = {k[len(prefix):]: v for k, v in obj.items() if k.startswith(prefix)}
    missing = [k for k in PARAM_NAMES if k not in state]
    if missing:
        near = sorted(k for k in obj if k.endswith("embed_feature.weight"))
        hint = f"; keys ending in embed_feature.weight: {near} (use --prefix)" if near else ""
        raise Malformed(f"{path}: with prefix {prefix!r}, missing {missing}{hint}")
    return {k: state[k].detach().float().contiguous() for k in PARAM_NAMES}


def cmd_export(args) -> int:
    from safetensors.torch import save_file

    if args.source:
        state = load_torch_state(args.source, args.prefix)
        d, h1, h2 = head_sizes(state)
        head = TGraphHead(d, h1, h2)
        head.load_state_dict(state, strict=True)
    else:
        if args.feature_dim is None:
            print("error: --feature-dim is required without --from", file=sys.stderr)
            return 2
        torch.manual_seed(args.seed)
        head = TGraphHead(args.feature_dim, args.hidden1, args.hidden2)
    state = {k: v.detach().contiguous() for k, v in head.state_dict().items()}
    save_file(state, args.out)
    d, h1, h2 = head_sizes(state)
    count = sum(v.numel() for v in state.values())
    print(f"wrote {args.out}: official T-Graph head state_dict, D={d} H1={h1} H2={h2}, {count} parameters")
    return 0


# ---------------------------------------------------------------------------------------------
# selftest
# ---------------------------------------------------------------------------------------------

def fake_checkpoint(path: str, head: TGraphHead, repr_: str, moments=None, step: int = 0,
                    rename: Optional[Dict[str, str]] = None) -> None:
    """What tgraph writes, produced from PyTorch."""
    tensors = {}
    for name, p in head.state_dict().items():
        tensors[(rename or {}).get(name, name)] = p.detach().float()
        m = moments[name] if moments else {"exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
        tensors[f"{OPT_PREFIX}exp_avg.{name}"] = m["exp_avg"].float()
        tensors[f"{OPT_PREFIX}exp_avg_sq.{name}"] = m["exp_avg_sq"].float()
    d, h1, h2 = head_sizes(head.state_dict())
    config = {"feature_dim": d, "hidden1": h1, "hidden2": h2, "repr": repr_,
              "negative_slope": head.negative_slope}
    write_safetensors(path, tensors, {"format": FORMAT, "step": str(step), "config": json.dumps(config)})


def cmd_selftest(args) -> int:
    parser = build_parser()
    failures: List[str] = []

    def expect(label: str, argv: List[str], want: int, says: str = "") -> None:
        """Runs one command; its exit code must be `want` and its output contain `says`."""
        import contextlib
        import io

        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            try:
                got = run(parser.parse_args(argv))
            except SystemExit as err:  # argparse
                got = err.code
        ok = got == want and says in out.getvalue()
        print(f"  {'ok' if ok else 'WRONG':5} {label}: exit {got} (want {want})"
              + (f", says {says!r}" if says and ok else f", output {out.getvalue().strip()!r}" if says else ""))
        if not ok:
            failures.append(label)

    with tempfile.TemporaryDirectory() as tmp:
        p = lambda name: os.path.join(tmp, name)  # noqa: E731
        offsets = [0, 3, 5, 9]
        feats = torch.randn(9, 5, generator=torch.Generator().manual_seed(1))
        for repr_ in REPRS:
            print(f"{repr_}:")
            torch.manual_seed(7)
            head = TGraphHead(5, 7, 4, negative_slope=0.05)
            write_safetensors(p("in.safetensors"), {"features": feats,
                                                    "offsets": torch.tensor(offsets, dtype=torch.int64)},
                              {"repr": repr_})
            with torch.no_grad():
                pred = predict(head, feats, offsets, repr_)
            fake_checkpoint(p("ckpt.safetensors"), head, repr_)
            write_safetensors(p("pred.safetensors"), {"pred": pred}, {})
            base = ["check", "--checkpoint", p("ckpt.safetensors"), "--input", p("in.safetensors"),
                    "--pred", p("pred.safetensors")]
            expect("fresh checkpoint, zero AdamW state", base, 0)

            # Two real AdamW steps, so the checkpoint carries non-zero moments and step 2.
            opt = torch.optim.AdamW(head.parameters(), lr=1e-2)
            for _ in range(2):
                opt.zero_grad()
                predict(head, feats, offsets, repr_).square().mean().backward()
                opt.step()
            names = [n for n, _ in head.named_parameters()]
            moments = {n: {"exp_avg": opt.state[q]["exp_avg"], "exp_avg_sq": opt.state[q]["exp_avg_sq"]}
                       for n, q in zip(names, head.parameters())}
            with torch.no_grad():
                pred = predict(head, feats, offsets, repr_)
            fake_checkpoint(p("ckpt.safetensors"), head, repr_, moments, step=2)
            write_safetensors(p("pred.safetensors"), {"pred": pred}, {})
            expect("trained checkpoint, step 2", base, 0)

            noisy = pred + 1e-6 * pred.abs().max() * torch.randn(pred.shape, generator=torch.Generator().manual_seed(3))
            write_safetensors(p("pred.safetensors"), {"pred": noisy}, {})
            expect("pred with 1e-6 noise", base, 0)
            write_safetensors(p("pred.safetensors"), {"pred": pred + 1e-3 * pred.abs().max()}, {})
            expect("pred off by 1e-3", base, 1)
            if repr_ == "pair-t":
                swapped = pred.view(-1, 2, 3).flip(1).reshape(-1, 3)
                write_safetensors(p("pred.safetensors"), {"pred": swapped}, {})
                expect("pair-t orientations swapped", base, 1)
                write_safetensors(p("pred.safetensors"), {"pred": pred - torch.tensor([0.0, 0.0, 1.0])}, {})
                expect("pair-t without + e3", base, 1)
            else:
                a, b = 1, 2  # pairs (0,2) and (1,2) of sequence 0 exchanged
                order = list(range(pred.shape[0]))
                order[a], order[b] = b, a
                write_safetensors(p("pred.safetensors"), {"pred": pred[order]}, {})
                expect("pair order broken", base, 1)
            write_safetensors(p("pred.safetensors"), {"pred": pred[:-1]}, {})
            expect("pred one row short", base, 2)
            write_safetensors(p("pred.safetensors"), {"pred": pred}, {})
            other_repr = [r for r in REPRS if r != repr_][0]
            expect("--repr of the checkpoint's own representation", base + ["--repr", repr_], 0)
            expect("--repr contradicting the checkpoint", base + ["--repr", other_repr], 2, says="contradicts")
            write_safetensors(p("other.safetensors"), {"features": feats,
                                                       "offsets": torch.tensor(offsets, dtype=torch.int64)},
                              {"repr": other_repr})
            expect("input metadata contradicting the checkpoint", base[:4] + [p("other.safetensors")] + base[5:], 2,
                   says="was trained as")

            fake_checkpoint(p("bad.safetensors"), head, repr_, rename={"block1.3.weight": "block1.2.weight"})
            expect("misnamed parameter", base[:2] + [p("bad.safetensors")] + base[3:], 2)
            other = TGraphHead(5, 7, 4, negative_slope=0.3)
            other.load_state_dict(head.state_dict())
            fake_checkpoint(p("bad.safetensors"), other, repr_)
            expect("different slope in config", base[:2] + [p("bad.safetensors")] + base[3:], 1)

        print("export:")
        expect("fresh head", ["export", "--out", p("official.safetensors"), "--feature-dim", "6",
                              "--hidden1", "8", "--hidden2", "5", "--seed", "3"], 0)
        state, meta = read_safetensors(p("official.safetensors"))
        fresh = TGraphHead(6, 8, 5)
        fresh.load_state_dict(state, strict=True)
        torch.save({"model": {f"tgraph.{k}": v for k, v in fresh.state_dict().items()},
                    "epoch": 3}, p("torch_ckpt.pt"))
        expect("from a torch.save checkpoint, --prefix tgraph.",
               ["export", "--out", p("again.safetensors"), "--from", p("torch_ckpt.pt"), "--prefix", "tgraph."], 0)
        again, _ = read_safetensors(p("again.safetensors"))
        same = sorted(again) == sorted(state) and all(torch.equal(again[k], state[k]) for k in state)
        print(f"  {'ok' if same else 'WRONG':5} round trip keeps every tensor bit for bit")
        if not same:
            failures.append("export round trip")
        expect("from a torch.save checkpoint without the prefix",
               ["export", "--out", p("again.safetensors"), "--from", p("torch_ckpt.pt")], 2)

    if failures:
        print(f"selftest FAILED: {failures}")
        return 1
    print("selftest passed")
    return 0


# ---------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog="See the module docstring for the file formats.")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="compare a tgraph checkpoint's predictions with PyTorch")
    c.add_argument("--checkpoint", required=True, help="tgraph checkpoint (.safetensors)")
    c.add_argument("--input", required=True, help="batch in the replay-input format (features, offsets)")
    c.add_argument("--pred", required=True, help="what `tgraph predict` wrote (tensor 'pred' [R, 3])")
    c.add_argument("--repr", choices=REPRS, help="the representation you expect; an error if the checkpoint's config says otherwise")
    c.add_argument("--tol", type=float, default=1e-4, help="allowed error relative to max |pred| (1e-4)")
    e = sub.add_parser("export", help="save an official-module state_dict for tgraph to load")
    e.add_argument("--out", required=True, help="output .safetensors")
    e.add_argument("--feature-dim", type=int, help="D, per-camera feature size (official 2096)")
    e.add_argument("--hidden1", type=int, default=1024, help="H1 (1024)")
    e.add_argument("--hidden2", type=int, default=512, help="H2 (512)")
    e.add_argument("--seed", type=int, default=0, help="torch.manual_seed for the fresh head (0)")
    e.add_argument("--from", dest="source", help="take the head from this PyTorch checkpoint "
                   "(.pt/.pth via torch.load, or .safetensors) instead of a fresh one")
    e.add_argument("--prefix", default="", help="key prefix of the head inside --from, e.g. 'tgraph_head.'")
    sub.add_parser("selftest", help="check this script against faked checkpoints")
    return parser


def run(args, quiet: bool = False) -> int:
    import contextlib
    import io

    sink = io.StringIO()
    with contextlib.redirect_stdout(sink) if quiet else contextlib.nullcontext():
        try:
            if args.command == "check":
                return cmd_check(args)
            if args.command == "export":
                return cmd_export(args)
            return cmd_selftest(args)
        except Malformed as err:
            print(f"error: {err}", file=sys.stdout if quiet else sys.stderr)
            return 2


def main(argv: Optional[List[str]] = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
