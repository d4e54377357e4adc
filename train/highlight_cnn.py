"""Train `toothbench-cnn`, a small convolutional highlight remover, on toothbench's own renders.

Offline only: this script imports torch (a CPU build is enough); toothbench itself runs the exported
model through onnxruntime (`recon.highlight_methods.onnx_method`, method ``toothbench-cnn``).

Data. Image / diffuse pairs (image.png, diffuse.png: the same view and exposure with every specular
lobe off) of the ``test_small`` scene at ``render.scale = 0.5`` (640x360, 8 spp, the ``fast``
preset), rendered on seeds reserved for training: 100 and 101 without wetness geometry, 102 and 103
with a saliva film and droplets (`WET`). The held-out test split uses seeds 200 (dry) and 201 (wet);
training never reads it. Patches of `PATCH_PX` pixels are drawn at random around the teeth (half of
them centred on a highlight.png pixel), flipped and turned at random.

Model. A three-level U-Net (16, 32, 64 channels; 3x3 convolutions, ReLU, stride-2 convolutions down,
2x2 transposed convolutions up) predicting a residual added to the input: out = x + f(x), with the
last layer zero-initialised so that training starts from the untouched input (the ``none`` method).
Input and output: (1, 3, H, W) float32 sRGB in [0, 1] (layout nchw, range 0-1, linear false), H and W
multiples of 4. The ONNX graph is written by hand with `onnx.helper` from the trained weights (no
dependency on torch's exporter), its layout declared in the model's metadata (``toothbench.*`` keys,
read by the onnx method), and checked against torch's output before it is saved.

Rerun (about 20 minutes on two cores)::

    pip install torch --index-url https://download.pytorch.org/whl/cpu     # CPU build, training only
    python train/highlight_cnn.py generate --split train --out runs/hlcnn --n 12
    python train/highlight_cnn.py train --data runs/hlcnn/train \\
        --out recon/highlight_methods/models/toothbench_cnn.onnx
    python train/highlight_cnn.py generate --split test --out runs/hlcnn --n 8
    python train/highlight_cnn.py score --data runs/hlcnn/test --out runs/hlcnn/lab   # the lab table
    toothbench highlight score runs/hlcnn/test/seed200-dry --method toothbench-cnn   # one dataset

References
----------
Ronneberger O, Fischer P, Brox T. U-Net: convolutional networks for biomedical image segmentation.
MICCAI 2015.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SCENE = "test_small"
SCALE = 0.5
WET = {"wetness.film_thickness_mm": 0.05, "wetness.droplets_per_mm2": 1.0}
# split -> scene, (seed, wet) per dataset; only "train" is ever trained on
SPLITS = {"train": ("test_small", ((100, False), (101, False), (102, True), (103, True))),
          "test": ("test_small", ((200, False), (201, True))),
          "test-sss": ("sss", ((200, False), (201, True)))}
LAB_METHODS = ("none", "telea", "ns", "yang2010", "shen2013", "shen2009", "shen2008", "yamamoto2019",
               "yang2010-enamel", "shen2013-enamel", "dichromatic-lsq", "toothbench-cnn", "tan2005", "yoon2006",
               "akashi2016")
CHANNELS = (16, 32, 64)
PATCH_PX = 64
MULTIPLE = 4


def dataset_name(seed: int, wet: bool) -> str:
    return f"seed{seed}-{'wet' if wet else 'dry'}"


def generate_split(split: str, out: Path, *, n: int) -> list[Path]:
    """Render the datasets of `split` (`SPLITS`) into out/<split>/seed<S>-<dry|wet>/ (resumable)."""
    from eval.suite_config import set_scene_field
    from synth.generation import generate
    from synth.scene_config import load_scene, scene_from_dict

    folders = []
    name, datasets = SPLITS[split]
    for seed, wet in datasets:
        scene = load_scene(name).model_dump(mode="json")
        set_scene_field(scene, "render.scale", SCALE, what="highlight_cnn")
        for key, value in (WET if wet else {}).items():
            set_scene_field(scene, key, value, what="highlight_cnn")
        folder = out / split / dataset_name(seed, wet)
        start = time.perf_counter()
        generate(scene_from_dict(scene, source=f"{name} (highlight_cnn)"), folder, n=n, seed=seed,
                 resume=folder.exists(), scene_file=f"{name} scale={SCALE} wet={wet}")
        print(f"{folder}: {n} samples in {time.perf_counter() - start:.0f} s", flush=True)
        folders.append(folder)
    return folders


# -- data -------------------------------------------------------------------------------------------

def load_pairs(root: Path) -> list[dict]:
    """Every sample under `root` (datasets of one split): image, diffuse, highlight, teeth."""
    from synth import Dataset

    pairs = []
    for folder in sorted(p.parent for p in root.glob("*/manifest.jsonl")):
        seed = int(json.loads((folder / "dataset.json").read_text())["seed"])
        if seed not in {s for s, _ in SPLITS["train"][1]}:
            raise SystemExit(f"{folder}: seed {seed} is not a training seed {SPLITS['train'][1]}")
        for sample in Dataset(folder):
            teeth = sample.labels >= 11
            pairs.append({"image": sample.image, "diffuse": sample.diffuse, "teeth": teeth,
                          "highlight": sample.highlight & teeth, "name": f"{folder.name}/{sample.id}"})
    if not pairs:
        raise SystemExit(f"{root}: no datasets; run 'generate --split train' first")
    return pairs


def draw_patches(pairs: list[dict], n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """n random patches (x, y, w): (n, 3, P, P) float32 in [0, 1] and (n, 1, P, P) loss weights."""
    p = PATCH_PX
    xs, ys, ws = [], [], []
    for _ in range(n):
        pair = pairs[rng.integers(len(pairs))]
        where = pair["highlight"] if rng.random() < 0.5 and pair["highlight"].any() else pair["teeth"]
        rows, cols = np.nonzero(where)
        k = rng.integers(len(rows))
        h, w = where.shape
        y0 = int(np.clip(rows[k] - p // 2 + rng.integers(-p // 4, p // 4 + 1), 0, h - p))
        x0 = int(np.clip(cols[k] - p // 2 + rng.integers(-p // 4, p // 4 + 1), 0, w - p))
        box = (slice(y0, y0 + p), slice(x0, x0 + p))
        stack = np.concatenate([pair["image"][box], pair["diffuse"][box],
                                pair["highlight"][box][..., None] * 255,
                                pair["teeth"][box][..., None] * 255], -1)
        stack = np.rot90(stack, rng.integers(4))
        if rng.random() < 0.5:
            stack = stack[:, ::-1]
        stack = np.ascontiguousarray(stack.transpose(2, 0, 1), np.float32) / 255.0
        xs.append(stack[:3])
        ys.append(stack[3:6])
        # the scores are taken on the teeth; their highlights count three times more
        ws.append(0.25 + stack[7:8] + 3.0 * stack[6:7])
    return np.stack(xs), np.stack(ys), np.stack(ws)


# -- model ------------------------------------------------------------------------------------------

def build_model():
    import torch
    from torch import nn

    c0, c1, c2 = CHANNELS

    def block(cin, cout, stride=1):
        return [nn.Conv2d(cin, cout, 3, stride, 1), nn.ReLU()]

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.e0 = nn.Sequential(*block(3, c0), *block(c0, c0))
            self.e1 = nn.Sequential(*block(c0, c1, 2), *block(c1, c1))
            self.e2 = nn.Sequential(*block(c1, c2, 2), *block(c2, c2))
            self.up1 = nn.ConvTranspose2d(c2, c1, 2, 2)
            self.d1 = nn.Sequential(*block(2 * c1, c1), *block(c1, c1))
            self.up0 = nn.ConvTranspose2d(c1, c0, 2, 2)
            self.d0 = nn.Sequential(*block(2 * c0, c0), *block(c0, c0))
            self.head = nn.Conv2d(c0, 3, 1)
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

        def forward(self, x):
            f0 = self.e0(x)
            f1 = self.e1(f0)
            f2 = self.e2(f1)
            g1 = self.d1(torch.cat([torch.relu(self.up1(f2)), f1], 1))
            g0 = self.d0(torch.cat([torch.relu(self.up0(g1)), f0], 1))
            return x + self.head(g0)

    return UNet()


def export_onnx(model, path: Path, metadata: dict) -> None:
    """Write `model` as an ONNX graph built node by node (module docstring)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []

    def weights(module, name):
        inits.append(numpy_helper.from_array(module.weight.detach().numpy().astype(np.float32), f"{name}.w"))
        inits.append(numpy_helper.from_array(module.bias.detach().numpy().astype(np.float32), f"{name}.b"))
        return [f"{name}.w", f"{name}.b"]

    def conv(x, module, name, relu=True):
        k, s = module.kernel_size[0], module.stride[0]
        p = module.padding[0]
        nodes.append(helper.make_node("Conv", [x, *weights(module, name)], [name], kernel_shape=[k, k],
                                      strides=[s, s], pads=[p, p, p, p]))
        if not relu:
            return name
        nodes.append(helper.make_node("Relu", [name], [f"{name}.r"]))
        return f"{name}.r"

    def seq(x, sequential, name):
        convs = [m for m in sequential if m.__class__.__name__ == "Conv2d"]
        for i, module in enumerate(convs):
            x = conv(x, module, f"{name}.{i}")
        return x

    def up(x, module, name):
        nodes.append(helper.make_node("ConvTranspose", [x, *weights(module, name)], [name],
                                      kernel_shape=[2, 2], strides=[2, 2]))
        nodes.append(helper.make_node("Relu", [name], [f"{name}.r"]))
        return f"{name}.r"

    f0 = seq("image", model.e0, "e0")
    f1 = seq(f0, model.e1, "e1")
    f2 = seq(f1, model.e2, "e2")
    nodes.append(helper.make_node("Concat", [up(f2, model.up1, "up1"), f1], ["cat1"], axis=1))
    g1 = seq("cat1", model.d1, "d1")
    nodes.append(helper.make_node("Concat", [up(g1, model.up0, "up0"), f0], ["cat0"], axis=1))
    g0 = seq("cat0", model.d0, "d0")
    nodes.append(helper.make_node("Add", ["image", conv(g0, model.head, "head", relu=False)], ["diffuse"]))
    shape = [1, 3, "height", "width"]
    graph = helper.make_graph(nodes, "toothbench-cnn",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info("diffuse", TensorProto.FLOAT, shape)], inits)
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                                   producer_name="toothbench train/highlight_cnn.py")
    onnx_model.ir_version = 8
    helper.set_model_props(onnx_model, {k: str(v) for k, v in metadata.items()})
    onnx.checker.check_model(onnx_model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(onnx_model, str(path))


def train(data: Path, out: Path, *, steps: int, batch: int, lr: float, seed: int,
          max_minutes: float) -> dict:
    """Train on the patches of `data` (the train split) and export the model to `out`."""
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(seed)
    pairs = load_pairs(data)
    val_pairs = pairs[9::10]
    fit_pairs = [p for i, p in enumerate(pairs) if i % 10 != 9]
    val = [torch.from_numpy(a) for a in draw_patches(val_pairs, 128, np.random.default_rng(seed + 1))]
    model = build_model()
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)

    def val_loss():
        with torch.no_grad():
            x, y, w = val
            return float((w * (model(x) - y).abs()).mean()), float((w * (x - y).abs()).mean())

    # the learning rate follows a cosine over the time budget (or the steps, whichever ends first),
    # after a 3 % warm-up, so a run cut short by --max-minutes still ends annealed
    start, log, done = time.perf_counter(), [], 0
    for step in range(steps):
        progress = max(step / steps, (time.perf_counter() - start) / (60 * max_minutes))
        if progress >= 1:
            print(f"stopping at step {done}: --max-minutes {max_minutes} reached", flush=True)
            break
        for group in optimiser.param_groups:
            group["lr"] = lr * min(1.0, progress / 0.03) * 0.5 * (1 + np.cos(np.pi * progress))
        x, y, w = (torch.from_numpy(a) for a in draw_patches(fit_pairs, batch, rng))
        loss = (w * (model(x) - y).abs()).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        done = step + 1
        if step % 50 == 0 or done == steps:
            v, v0 = val_loss()
            log.append({"step": done, "train_l1": loss.item(), "val_l1": v, "val_l1_none": v0,
                        "lr": optimiser.param_groups[0]["lr"], "s": round(time.perf_counter() - start, 1)})
            print(json.dumps(log[-1]), flush=True)
    v, v0 = val_loss()
    log.append({"step": done, "val_l1": v, "val_l1_none": v0, "s": round(time.perf_counter() - start, 1)})
    seconds = time.perf_counter() - start
    model.eval()
    info = {"toothbench.layout": "nchw", "toothbench.range": "0-1", "toothbench.linear": "false",
            "toothbench.pad_multiple": MULTIPLE,
            "train.scene": f"{SCENE} render.scale={SCALE} ({'; '.join(f'{k}={v}' for k, v in WET.items())} "
                           "on the wet seeds)",
            "train.seeds": json.dumps([{"seed": s, "wet": w} for s, w in SPLITS["train"][1]]),
            "train.samples": len(pairs), "train.steps": done, "train.batch": batch,
            "train.patch_px": PATCH_PX, "train.seconds": round(seconds), "train.channels": str(CHANNELS),
            "train.val_l1": round(log[-1]["val_l1"], 5),
            "train.val_l1_none": round(log[-1]["val_l1_none"], 5)}
    export_onnx(model, out, info)
    _check_export(model, out)
    summary = {**info, "log": log, "model_bytes": out.stat().st_size,
               "parameters": sum(p.numel() for p in model.parameters())}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {summary['parameters']} parameters) after "
          f"{done} steps in {seconds / 60:.1f} min", flush=True)
    return summary


def _check_export(model, path: Path) -> None:
    """The ONNX graph gives torch's output (to float32 rounding) on a random non-square input."""
    import onnxruntime
    import torch

    x = np.random.default_rng(0).random((1, 3, 52, 76), np.float32)
    with torch.no_grad():
        expected = model(torch.from_numpy(x)).numpy()
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"image": x})[0]
    error = float(np.abs(got - expected).max())
    if error > 1e-4:
        raise SystemExit(f"{path}: onnxruntime differs from torch by {error}; the export is wrong")


def score(data: Path, out: Path, *, methods: tuple[str, ...] = LAB_METHODS):
    """Score `methods` in the highlight lab on every dataset under `data` (a test split).

    Writes out/<dataset>/<method>/scores.csv|json and out/lab.csv (means per dataset and method),
    and prints the table as Markdown.
    """
    import pandas as pd

    from eval.highlight import score_dataset

    columns = ("psnr_db", "psnr_gain_db", "psnr_highlight_db", "ssim", "ciede2000", "f1", "energy_left",
               "method_s")
    rows = []
    for folder in sorted(p.parent for p in data.glob("*/manifest.jsonl")):
        seed = int(json.loads((folder / "dataset.json").read_text())["seed"])
        if seed in {s for s, _ in SPLITS["train"][1]}:
            raise SystemExit(f"{folder}: seed {seed} is a training seed; score held-out seeds only")
        for method in methods:
            scored = score_dataset(folder, method=method, out=out / folder.name / method)
            summary = scored.summary()
            rows.append({"dataset": folder.name, "seed": seed, "method": method, "n": summary["n"],
                         **{c: summary.get(c) for c in columns}})
            print(json.dumps(rows[-1]), flush=True)
    table = pd.DataFrame(rows)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "lab.csv", index=False)
    print(table.to_markdown(index=False, floatfmt=".4g") if _has_tabulate() else table.to_string())
    return table


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="render the train or test split")
    gen.add_argument("--split", choices=sorted(SPLITS), required=True)
    gen.add_argument("--out", type=Path, required=True)
    gen.add_argument("--n", type=int, default=12, help="samples per dataset")
    fit = sub.add_parser("train", help="train on the train split and export the ONNX model")
    fit.add_argument("--data", type=Path, required=True, help="the train split's folder")
    fit.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    fit.add_argument("--steps", type=int, default=20000, help="at most this many steps")
    fit.add_argument("--batch", type=int, default=16)
    fit.add_argument("--lr", type=float, default=2e-3)
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--max-minutes", type=float, default=12.0, help="training time budget")
    lab = sub.add_parser("score", help="score the lab's methods on a test split")
    lab.add_argument("--data", type=Path, required=True, help="a test split's folder")
    lab.add_argument("--out", type=Path, required=True)
    lab.add_argument("--methods", nargs="+", default=list(LAB_METHODS))
    args = parser.parse_args(argv)
    if args.command == "generate":
        generate_split(args.split, args.out, n=args.n)
    elif args.command == "score":
        score(args.data, args.out, methods=tuple(args.methods))
    else:
        train(args.data, args.out, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
              max_minutes=args.max_minutes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
