#!/usr/bin/env python3
"""Supervised probe: how well can the agent's observation (scene feature + object context grid + target
word vector) tell whether the target is visible, i.e. whether Done would succeed? A small MLP per input
set is trained on the (state, target) pairs of some rooms and tested on others; "box area" adds the
target's largest box share, which the grid does not carry (it marks box centres only); "box-extent grid"
is the grid of `env.object_grid = "extent"` (each box's similarity over every cell the box covers).

    .venv/bin/python deploy/probe_visibility.py FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401 \
        FloorPlan21,FloorPlan221,FloorPlan321,FloorPlan421 [--dataset data/rooms]

Prints the share of visible pairs, of pairs with the target in view (a box at any distance), and the
recall / precision of "visible" for each input set (docs/experiments/what-makes-it-learn.md).
"""
import argparse, json, os, numpy as np, torch
from safetensors.numpy import load_file
from safetensors import safe_open
torch.manual_seed(0); np.random.seed(0); torch.set_num_threads(1)
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("train_rooms"); ap.add_argument("test_rooms"); ap.add_argument("--dataset", default="data/rooms")
args = ap.parse_args()
def data(room):
    path = os.path.join(args.dataset, f"{room}.safetensors")
    if not os.path.exists(path):
        raise SystemExit(f"{path} is missing (fix: omt-sim build --scenes {room} --out {args.dataset})")
    a = load_file(path)
    with safe_open(path, "np") as f:
        m = json.loads(f.metadata()["omt"])
    names = m["object_names"]; W, H = 400, 300
    feats = a["features"].astype(np.float32); N = len(feats)
    off, cls, bb = a["det_offsets"], a["det_class"].astype(np.int64), a["det_bbox"].astype(np.float32)
    voff, vis = a["visible_offsets"], a["visible_objects"]
    wv = a["object_vector"]; wv = wv / np.maximum(np.linalg.norm(wv, axis=1, keepdims=True), 1e-9)
    out = []
    for t in m["targets"]:
        tid = names.index(t); sim = wv @ wv[tid]
        grid = np.zeros((N, 16, 16), np.float32); ext = np.zeros((N, 16, 16), np.float32); area = np.zeros(N, np.float32); y = np.zeros(N, np.float32)
        for i in range(N):
            for d in range(off[i], off[i + 1]):
                x1, y1, x2, y2 = bb[d]; cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
                gx = min(int(cx * 15 / W), 15); gy = min(int(cy * 15 / H), 15)
                grid[i, gy, gx] = max(grid[i, gy, gx], sim[cls[d]])
                ex1, ex2 = min(int(x1 * 15 / W), 15), min(int((x2 - 1) * 15 / W), 15)
                ey1, ey2 = min(int(y1 * 15 / H), 15), min(int((y2 - 1) * 15 / H), 15)
                ext[i, ey1:ey2 + 1, ex1:ex2 + 1] = np.maximum(ext[i, ey1:ey2 + 1, ex1:ex2 + 1], sim[cls[d]])
                if cls[d] == tid: area[i] = max(area[i], (x2 - x1) * (y2 - y1) / (W * H))
            y[i] = float(tid in vis[voff[i]:voff[i + 1]])
        out.append((feats, grid, np.repeat(wv[tid][None], N, 0), area, y, ext))
    return out
def stack(rooms):
    parts = [p for r in rooms for p in data(r)]
    return [np.concatenate([p[k] for p in parts]) for k in range(6)]
train = stack(args.train_rooms.split(",")); test = stack(args.test_rooms.split(","))
for name, (f, g, w, a, y, _) in [("train", train), ("test", test)]:
    inview = (g.reshape(len(g), -1) >= 0.999).any(1)
    print(f"{name}: {len(y)} (state, target) pairs, visible {y.mean():.3f}, target in view {inview.mean():.3f}, "
          f"P(visible | in view) {y[inview].mean():.3f}")
def fit(use, label):
    def x(d):
        f, g, w, a, _, e = d
        cols = []
        if "extent" in use: cols.append(e.reshape(len(e), -1))
        if "feat" in use: cols.append(f)
        if "grid" in use: cols.append(g.reshape(len(g), -1))
        if "word" in use: cols.append(w)
        if "area" in use: cols.append(np.stack([a, np.sqrt(a)], 1) * 10)
        return torch.tensor(np.concatenate(cols, 1))
    xtr, ytr, xte, yte = x(train), torch.tensor(train[4]), x(test), torch.tensor(test[4])
    net = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 1))
    opt = torch.optim.Adam(net.parameters(), 1e-3); pos = ytr.mean()
    lossf = torch.nn.BCEWithLogitsLoss(pos_weight=(1 - pos) / pos)
    for epoch in range(30):
        perm = torch.randperm(len(xtr))
        for i in range(0, len(xtr), 256):
            b = perm[i:i + 256]; opt.zero_grad(); lossf(net(xtr[b]).squeeze(-1), ytr[b]).backward(); opt.step()
    with torch.no_grad():
        for nm, xx, yy in [("train", xtr, ytr), ("test", xte, yte)]:
            p = net(xx).squeeze(-1) > 0
            tp = (p & (yy > 0)).sum().item(); fp = (p & (yy == 0)).sum().item(); fn = (~p & (yy > 0)).sum().item()
            print(f"  {label:28s} {nm}: recall {tp / max(tp + fn, 1):.3f} precision {tp / max(tp + fp, 1):.3f}")
fit({"grid", "word"}, "grid + word")
fit({"feat", "grid", "word"}, "feature + grid + word")
fit({"grid", "word", "area"}, "grid + word + box area")
fit({"extent", "word"}, "box-extent grid + word")
fit({"feat", "extent", "word"}, "feature + box-extent grid + word")
