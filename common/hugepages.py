"""Transparent huge pages for torch's CPU allocator in the learner's processes.

Imported for its effect, before torch: `THP_MEM_ALLOC_ENABLE=1` (unless the environment already
sets it) makes torch align its large CPU buffers to 2 MiB and ask the kernel for huge pages
(madvise), which takes TLB misses out of the learner's big activations: the `small` SelfDreamer
update ran 12-15% faster on a 2-core CPU, its peak memory 1-4% higher (README "The learner").
torch reads the variable once, at its first allocation, so this module must be imported before
torch is: `cloud/__init__.py` does, and so does `selfdreamer-train` (deploy/single.py).
`THP_MEM_ALLOC_ENABLE=0` turns it off. The edges do not import it: their inference is small.
"""
import os

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
