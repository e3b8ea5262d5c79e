"""Micro-benchmarks of the per-sample kernels (docs/model.md, "Performance notes"), forward and backward.

    python bench/kernels.py [--samples 20000] [--device cpu] [--json bench/results/kernels.json]

- ``lookup``: the K = 3 level lookups of a grid at random points in the box: the `concat` motion basis
  (64 x 17^3, points without gradient) and the appearance grid (4 x 65^3, gradients for grid and points),
  each through 3D ``grid_sample`` (the reference) and the package's own path (``multi_distance_sample``);
- ``mlp``: ``F_a``'s encoding and MLP (12 grid features and the ray directions positionally encoded with 4
  frequencies: 108 + 27 inputs; 64 hidden units, 4 outputs, per-ray direction bias by ray index) in
  float32 and bfloat16, the sample count changing from call to call as in training (each count met once
  before it is timed: oneDNN compiles a bfloat16 kernel per padded size, once).

Median milliseconds of 7 calls after 2 to warm up (the memory of the first calls is reused, as in training).
Prints each figure and writes all as JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from avatarmav.avatar.model.grids import multi_distance_sample, sample_blocks
from avatarmav.avatar.model.mlp import MLP


def median_ms(call, device: torch.device, repeats: int = 7, warmup: int = 2) -> float:
    for i in range(warmup):
        call(i)
    times = []
    for i in range(repeats):
        sync(device)
        start = time.perf_counter()
        call(i)
        sync(device)
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def lookup_figures(samples: int, device: torch.device) -> list[dict]:
    rows = []
    blocks = sample_blocks(device)
    for name, channels, vertices, point_grad in (("concat basis", 64, 17, False), ("appearance", 4, 65, True)):
        grid = torch.randn(channels, vertices, vertices, vertices, device=device, requires_grad=True)
        points = (torch.rand(blocks, samples // blocks, 3, device=device) * 1.8 - 0.9).requires_grad_(point_grad)
        upstream = torch.randn(blocks, 3 * channels, samples // blocks, device=device)
        for impl, method in (("grid_sample 3D", "reference"), ("avatarmav", "auto")):
            with torch.no_grad():
                forward = median_ms(lambda _: multi_distance_sample(grid, points, 3, method), device)
            both = median_ms(lambda _: multi_distance_sample(grid, points, 3, method).backward(upstream), device)
            rows.append({"grid": name, "impl": impl, "samples": samples, "forward_ms": forward,
                         "forward_backward_ms": both})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def mlp_figures(samples: int, device: torch.device) -> list[dict]:
    rows = []
    blocks, rays = sample_blocks(device), 1024
    net = MLP(12, 64, 1, 4, ray_dim=3, cond_dim=32, n_freqs=4).to(device)
    inputs = []
    for i in range(7):  # a new sample count for each call, as in training
        n = (samples + 97 * i) // blocks
        inputs.append((torch.randn(blocks, 12, n, device=device, requires_grad=True),
                       torch.randint(0, rays, (blocks, n), device=device)))
    ray_input, cond = torch.randn(1, 3, rays, device=device), torch.randn(32, device=device)
    for precision in ("float32", "bfloat16"):
        net.precision = precision

        def step(i: int) -> None:
            x, index = inputs[i]
            net(x, ray_input, cond, index).sum().backward()

        timing = median_ms(step, device, warmup=len(inputs))
        rows.append({"precision": precision, "samples": samples, "forward_backward_ms": timing})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=20_000, help="samples per call (default: 20000, about "
                        "the motion field's share of a chunk of 1024 rays x 64 samples)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "kernels.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    result = {"threads": torch.get_num_threads(), "device": str(device),
              "lookup": lookup_figures(args.samples, device), "mlp": mlp_figures(args.samples, device)}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
