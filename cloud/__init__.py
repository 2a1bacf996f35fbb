"""cloud layer. Its processes allocate with transparent huge pages (common/hugepages.py, before torch)."""
from selfdreamer.common import hugepages  # noqa: F401  (for its effect: before any torch import)
