"""msfnet_caffe.runtime.allocator: the caching CPU allocator and glibc's mmap / trim thresholds, set by the command
line, not by imports."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest
from golden import CASES

from msfnet_caffe.runtime import allocator
from msfnet_caffe.errors import UsageError

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")

# Runs in a fresh process: the CLI's ``net`` command (or only the imports), then which allocator torch's CPU
# tensors have ("cache": the caching allocator) and whether a 64 MiB malloc block is still mmapped (glibc's
# default) or now comes from the heap (keep_freed_memory applied).
CHILD = """
import json, sys
import msfnet_caffe, msfnet_caffe.cli.command_line, msfnet_caffe.net, msfnet_caffe.ops, msfnet_caffe.cli.timing
from msfnet_caffe.runtime.allocator import caching_allocator_stats, large_blocks_are_mapped
if len(sys.argv) > 1:
    status = msfnet_caffe.cli.command_line.main(sys.argv[1:])
    assert status == 0, status
print(json.dumps({"cache": caching_allocator_stats().installed, "mapped": large_blocks_are_mapped()}))
"""


def child(*argv: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if k not in (allocator.ENV, "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")}
    done = subprocess.run([sys.executable, "-c", CHILD, *argv], capture_output=True, text=True, check=True,
                          env={**clean, **env})
    return json.loads(done.stdout.strip().splitlines()[-1])


NET = ("net", "--model", str(CASES / "conv_k3s1p1" / "net.prototxt"))


@glibc
def test_keep_freed_memory_applies_both_settings_in_a_fresh_process():
    code = ("import json; from msfnet_caffe.runtime.allocator import keep_freed_memory, large_blocks_are_mapped as m\n"
            "before = m(); t = keep_freed_memory()\n"
            "print(json.dumps({'before': before, 'after': m(), 'applied': t.applied, 'settings': t.settings}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")})
    result = json.loads(done.stdout)
    assert result["applied"] is True
    assert set(result["settings"]) == {"M_MMAP_THRESHOLD", "M_TRIM_THRESHOLD"}
    assert result["settings"]["M_MMAP_THRESHOLD"] >= 64 * 1024 * 1024  # what the probe's 64 MiB block needs
    assert result["before"] is True and result["after"] is False


@glibc
def test_importing_the_package_changes_no_allocator():
    assert child() == {"cache": False, "mapped": True}


@glibc
def test_the_command_line_installs_the_caching_allocator_unless_told_otherwise():
    assert child(*NET) == {"cache": True, "mapped": True}
    assert child(*NET, MSFNET_CAFFE_MALLOC="mallopt") == {"cache": False, "mapped": False}
    assert child(*NET, MSFNET_CAFFE_MALLOC="default") == {"cache": False, "mapped": True}
    assert child(*NET, MALLOC_MMAP_THRESHOLD_="1000000") == {"cache": False, "mapped": True}


def test_an_unknown_choice_is_a_usage_error():
    with pytest.raises(UsageError, match=r"MSFNET_CAFFE_MALLOC='cached': expected one of cache, mallopt, default"):
        allocator.cli_tuning({"MSFNET_CAFFE_MALLOC": "cached"})


# A fresh process: the same training iterations of a small net with torch's default allocator and then with
# the caching allocator (every large activation, gradient and history blob goes through it) give the same
# bits; the freed blocks are reused; release gives them back.
TRAINING = """
import json, sys, torch
import msfnet_caffe.ops
from msfnet_caffe import models
from msfnet_caffe.runtime import allocator
from msfnet_caffe.solver import Solver
from pathlib import Path
folder = Path(sys.argv[1])
net = folder / "net.prototxt"
net.write_text(models.render("msfnet_train.prototxt", data=None, batch=1, height=128, width=128))
prefix = folder / "snap"
(folder / "solver.prototxt").write_text(
    f'net: "{net}"\\ntype: "Adam"\\nbase_lr: 0.001\\nmomentum: 0.9\\nmomentum2: 0.999\\nlr_policy: "fixed"\\n'
    f'weight_decay: 0.0004\\nmax_iter: 10\\ndisplay: 0\\nsnapshot_prefix: "{prefix}"\\nrandom_seed: 0\\n')
g = torch.Generator().manual_seed(0)
feeds = {"image_left": torch.rand(1, 3, 128, 128, generator=g) * 255,
         "image_right": torch.rand(1, 3, 128, 128, generator=g) * 255,
         "disp_gt": torch.rand(1, 1, 128, 128, generator=g) * 20}
def train():
    solver = Solver(str(folder / "solver.prototxt"), train_feed=lambda i, j: feeds, device="cpu")
    solver.step(3)
    return [p.detach().clone() for p in solver.net.parameters()], float(solver.smoothed_loss)
plain, plain_loss = train()
tuning = allocator.cache_large_blocks()
cached, cached_loss = train()
stats = allocator.caching_allocator_stats()
again = allocator.cache_large_blocks()
released = allocator.release_cached_blocks()
after = allocator.caching_allocator_stats()
print(json.dumps({
    "same": plain_loss == cached_loss and all(torch.equal(a, b) for a, b in zip(plain, cached)),
    "describe": tuning.describe(), "installed": stats.installed, "hits": stats.hits, "misses": stats.misses,
    "bound": stats.mapped_bytes <= stats.peak_in_use_bytes * 9 // 8, "released": released,
    "cached_before": stats.cached_bytes, "cached_after": after.cached_bytes, "again": again.applied}))
"""


def test_the_caching_allocator_gives_the_same_training_bits_and_reuses_blocks(tmp_path):
    done = subprocess.run([sys.executable, "-c", TRAINING, str(tmp_path)], capture_output=True, text=True,
                          check=False)  # the assertion below shows the child's stderr
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["same"] is True
    assert result["installed"] is True and result["again"] is True
    assert result["describe"] == "caching CPU allocator: smallest cached block (bytes) = 1048576"
    assert result["hits"] > 2 * result["misses"] > 0  # three iterations of one pattern: mostly reuse
    assert result["bound"] is True
    assert result["cached_after"] == 0 and result["released"] >= result["cached_before"] > 0


def test_cli_tuning_leaves_the_users_own_glibc_settings():
    for environ in ({"MSFNET_CAFFE_MALLOC": "default"}, {"MALLOC_MMAP_THRESHOLD_": "1"},
                    {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1"}):
        tuning = allocator.cli_tuning(environ)
        assert not tuning.applied and tuning.reason and not tuning.settings


def test_not_glibc_is_a_no_op_with_a_reason(monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    tuning = allocator.keep_freed_memory()
    assert not tuning.applied and "not glibc" in tuning.reason
    assert allocator.large_blocks_are_mapped() is None
