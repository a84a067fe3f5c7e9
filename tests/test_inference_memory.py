"""A folder of pairs of many sizes runs in the memory of its largest pair: DisparityPredictor's one net,
reshaped for each size, holds no blob of an earlier pair (measured with the caching CPU allocator's peak, in a
fresh process, so that the figure is this run's alone)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import json, sys
import numpy as np
from msfnet_caffe.runtime.allocator import cache_large_blocks, caching_allocator_stats
from msfnet_caffe.inference import DisparityPredictor

cache_large_blocks()
model = sys.argv[1]
predictor = DisparityPredictor(model, None, allow_random_weights=True)
rng = np.random.default_rng(0)
sizes = [(256, 384), (100, 200), (130, 250), (64, 128), (192, 320), (120, 380)]  # the largest padded size first
pairs = [tuple(rng.uniform(0, 255, (h, w, 3)).astype(np.float32) for _ in range(2)) for h, w in sizes]
peaks, results = [], []
for left, right in pairs:
    results.append(predictor.predict(left, right))
    peaks.append(caching_allocator_stats().peak_in_use_bytes)
in_use = caching_allocator_stats().in_use_bytes
weights = sum(p.numel() * p.element_size() for p in predictor.net.parameters())
fresh_equal = [bool(np.array_equal(DisparityPredictor(model, None, allow_random_weights=True).predict(left, right),
                                   result))
               for (left, right), result in zip(pairs, results)]
print(json.dumps({"peaks": peaks, "in_use": in_use, "weights": weights, "fresh_equal": fresh_equal}))
"""


def test_a_folder_of_many_sizes_runs_in_the_memory_of_its_largest_pair(tmp_path):
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(REPO / "prototxt" / "msfnet_deploy.prototxt")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "OMP_NUM_THREADS": "1",
                               "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])})
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    peaks = report["peaks"]
    # After the largest pair, five pairs of five other sizes leave the peak where it was: nothing of an earlier
    # size is kept (a net per size, each holding its last pass's blobs, grew it by each size's blobs).
    assert peaks[0] > 50 * 2 ** 20, peaks  # the largest pair's activations are counted (blocks >= 1 MiB)
    assert max(peaks) <= peaks[0] * 1.02, peaks
    # Between pairs the net holds its weights and nothing else (the blocks of 1 MiB and more).
    assert report["in_use"] <= report["weights"] + 2 ** 20, report
    assert report["fresh_equal"] == [True] * len(peaks)  # bit for bit what a net built for each size gives
