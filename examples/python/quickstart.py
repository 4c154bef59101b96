import math, torch, tgraph
from tgraph.torch import TGraphHead

offsets = [0, 4, 9, 12]                              # 3 sequences of 4, 5 and 3 cameras
a = torch.rand(12, dtype=torch.float64) * 2 * math.pi  # cameras on a ring, facing the centre
c, s, z = a.cos(), a.sin(), torch.zeros(12, dtype=torch.float64)
R = torch.stack([torch.stack([-s, z, c], 1), torch.stack([z, z + 1, z], 1), torch.stack([-c, z, -s], 1)], 1)
t = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64).expand(12, 3)  # world-to-camera poses
targets, mask = tgraph.build_targets(R, t, offsets, repr="pair-t")

backbone = torch.nn.Sequential(torch.nn.Linear(2, 64), torch.nn.ReLU(), torch.nn.Linear(64, 32))
head = TGraphHead(32, h1=64, h2=32, repr="pair-t")      # runs on the engine's GPU adapter
opt = torch.optim.AdamW([*backbone.parameters(), *head.parameters()], lr=3e-3)
for step in range(150):
    features = backbone(torch.stack([c, s], 1).float())  # [N, D] per-camera features
    loss = head(features, offsets, targets, mask)        # add to your pose loss: L + λ·loss
    opt.zero_grad(); loss.backward(); opt.step()
    if step % 50 == 0 or step == 149: print(f"step {step:3d}  T-Graph loss {loss.item():.4f}  ({head.adapter})")
