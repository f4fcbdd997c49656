"""Dense random check of the proven reach-only tubes of ``certify_tube.py``'s records (nominal Pointbot).

For each proven record (``--reach-only-recurrence``): the starts simulated exactly (float64) must
reach ``G`` within the start tube's steps with ``V`` falling by the record's ``w_m`` per step, inside
``B`` and safe; 200,000 states of ``G`` (50,000 on its sphere) simulated for three times the
recurrence's steps must never leave ``B`` or enter an obstacle, and every excursion outside ``G``
must be shorter than the proven bound. A record whose witness was refit is checked with the refit
witness (its ``.witness.pt`` beside the record).

    python benchmarks/certify_tube_recheck.py growing   # or: salved (the default runs); [TASK] (pointbot1)
"""

import glob
import json
import sys

import torch

sys.path.insert(0, "benchmarks")
from pathlib import Path

from torchrl_salved.build import make_witness
from torchrl_salved.certify import load_run_models, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, float64_copy, run_witness

torch.set_num_threads(1)
which = sys.argv[1]
task = sys.argv[2] if len(sys.argv) > 2 else "pointbot1"
for p in sorted(glob.glob(f"benchmarks/results/certified/tube/records/{task}-*reach*.json")):
    r = json.load(open(p))
    if not r["proven"] or (which == "growing") != r["method"].startswith("salved:"):
        continue
    path = Path("benchmarks/cache/cells") / r["cell"]
    models = load_run_models(path)
    system = system_for_task(task, demo_states(models).cpu(), pad=0.1, disturbance=0.0)
    pol, src = run_witness(models)
    if (r.get("refit") or {}).get("witness_file"):
        pol = make_witness(models.config)
        pol.load_state_dict(torch.load(Path(p).parent / r["refit"]["witness_file"], weights_only=True))
        src = "refit"
    elif r.get("refit"):
        print(r["method"][:8], r["seed"], "refit witness not saved (record before witness files); skipped")
        continue
    pol, val = float64_copy(pol), float64_copy(models.value)
    margin = r["margin_weight"]

    def broken(x):
        """Unsafe or outside B, ``[M]``."""
        return system.unsafe(x, x)[0] | ((x < system.low) | (x > system.high)).any(-1)

    def step(x):
        return system.step_points(x, pol(x), torch.zeros_like(x))

    bad = 0
    with torch.no_grad():
        x, _ = _starts(models, system)
        done = x.norm(dim=-1) <= 1
        for _t in range(r["start"]["steps"] + 1):
            nxt = step(x)
            vn = torch.where(nxt.norm(dim=-1) <= 1, torch.zeros(len(x), dtype=torch.float64), val(nxt)[..., 0])
            bad += int((~done & ((vn - val(x)[..., 0] + margin > 1e-9) | broken(nxt))).sum())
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
            rb += int(broken(y).sum())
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
        "left B or unsafe",
        rb,
        flush=True,
    )
