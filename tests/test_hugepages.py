"""The learner's processes give torch's CPU allocator transparent huge pages (common/hugepages.py);
the environment can turn it off. Checked on the process itself: its AnonHugePages after a large
tensor (the kernel's THP mode here is `madvise`, which torch's allocator asks for)."""
import os
import subprocess
import sys

import pytest

PROBE = r'''
import {module}
import torch
x = torch.empty(64 << 20, dtype=torch.uint8)
x.fill_(1)
huge = [l for l in open("/proc/self/smaps_rollup") if l.startswith("AnonHugePages")][0].split()[1]
print(int(huge))
'''


def _thp_available() -> bool:
    try:
        return "[never]" not in open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return False


def _huge_kib(module: str, **env) -> int:
    environ = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    done = subprocess.run([sys.executable, "-c", PROBE.format(module=module)], capture_output=True, text=True,
                          timeout=120, env={**environ, **env})
    assert done.returncode == 0, done.stderr[-2000:]
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not _thp_available(), reason="the kernel has transparent huge pages off")
@pytest.mark.parametrize("module", ["selfdreamer.cloud.cli", "selfdreamer.deploy.single"])
def test_learner_processes_allocate_huge_pages_unless_told_not_to(module):
    assert _huge_kib(module) >= 32 << 10                         # most of the 64 MiB tensor
    assert _huge_kib(module, THP_MEM_ALLOC_ENABLE="0") < 32 << 10


def test_the_setting_is_left_to_the_environment_when_given():
    code = "import os; os.environ['THP_MEM_ALLOC_ENABLE'] = '0'; import selfdreamer.cloud; " \
           "print(os.environ['THP_MEM_ALLOC_ENABLE'])"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "0"
