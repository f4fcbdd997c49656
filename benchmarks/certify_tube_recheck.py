"""Dense random check of the proven reach-only tubes of ``certify_tube.py``'s records (nominal ``pointbot1``).

For each proven record (``--reach-only-recurrence``): the starts simulated exactly (float64) must
reach ``G`` within the start tube's steps with ``V`` falling by 0.25 per step, inside ``B``; 200,000
states of ``G`` (50,000 on its sphere) simulated for three times the recurrence's steps must never
leave ``B`` and every excursion outside ``G`` must be shorter than the proven bound.

    python benchmarks/certify_tube_recheck.py growing   # or: salved (the default runs)
"""

import glob
import json
import sys

import torch

sys.path.insert(0, "benchmarks")
from pathlib import Path

from torchrl_salved.certify import load_run_models, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, float64_copy, run_witness

torch.set_num_threads(1)
which = sys.argv[1]
for p in sorted(glob.glob("benchmarks/results/certified/tube/records/pointbot1-*reach*.json")):
    r = json.load(open(p))
    if not r["proven"] or (which == "growing") != r["method"].startswith("salved:"):
        continue
    path = Path("benchmarks/cache/cells") / r["cell"]
    models = load_run_models(path)
    system = system_for_task("pointbot1", demo_states(models).cpu(), pad=0.1, disturbance=0.0)
    pol, src = run_witness(models)
    pol, val = float64_copy(pol), float64_copy(models.value)

    def step(x):
        return system.step_points(x, pol(x), torch.zeros_like(x))

    bad = 0
    with torch.no_grad():
        x, _ = _starts(models, system)
        done = x.norm(dim=-1) <= 1
        for _t in range(r["start"]["steps"] + 1):
            nxt = step(x)
            vn = torch.where(nxt.norm(dim=-1) <= 1, torch.zeros(len(x), dtype=torch.float64), val(nxt)[..., 0])
            out = ((nxt < system.low) | (nxt > system.high)).any(-1)
            bad += int((~done & ((vn - val(x)[..., 0] + 0.25 > 1e-9) | out)).sum())
            x = torch.where(done[:, None], x, nxt)
            done |= x.norm(dim=-1) <= 1
        bad += int((~done).sum())
        g = torch.Generator().manual_seed(0)
        y = torch.randn(200000, 4, generator=g, dtype=torch.float64)
        y = y / y.norm(dim=-1, keepdim=True) * torch.rand(200000, 1, generator=g, dtype=torch.float64).pow(0.25)
        y[:50000] /= y[:50000].norm(dim=-1, keepdim=True)
        away = torch.zeros(200000, dtype=torch.long)
        worst = 0
        rb = 0
        for _ in range(3 * r["recurrence"]["steps"] + 10):
            y = step(y)
            rb += int(((y < system.low) | (y > system.high)).any(-1).sum())
            away = torch.where(y.norm(dim=-1) <= 1, torch.zeros_like(away), away + 1)
            worst = max(worst, int(away.max()))
    print(
        r["method"][:8],
        r["seed"],
        src,
        "start violations",
        bad,
        "| recurrence: longest excursion",
        worst,
        "proven bound",
        r["recurrence"]["steps"],
        "left B",
        rb,
        flush=True,
    )
