"""What the learner loops write to metrics.jsonl: the schema (schema.py: every field, its meaning and
its source) and the recorders that fill it from the components' `counters()` (recorder.py)."""
