"""Edge weight export/import and the architecture fingerprint."""

import dataclasses

import numpy as np
import pytest
import torch

from selfdreamer.common.config import load_config, replace_path
from selfdreamer.common.policy import Policy, policy_step
from selfdreamer.common.weights import WeightsMismatch, export_policy, fingerprint, import_policy
from selfdreamer.protocol import PolicyDelta, decode, encode
from selfdreamer.protocol.delta import apply_delta, delta_error, lossless_delta, quantized_delta, tensor_digest


@pytest.fixture
def cfg():
    return load_config("debug")


def _run(policy, obs, seed):
    torch.manual_seed(seed)
    carry, a1 = policy_step(policy, None, obs, np.ones(len(obs), bool), sample=True)
    carry, a2 = policy_step(policy, carry, obs, np.zeros(len(obs), bool), sample=False)
    return np.concatenate([a1, a2]), carry.state.deter.numpy()


def test_export_holds_exactly_the_edge_parameters(cfg):
    policy = Policy(cfg.model, 2)
    names = set(export_policy(policy, "float32"))
    assert all(n.startswith(("encoder.", "rssm.img_in.", "rssm.gru.", "rssm.obs_out.", "rssm.obs_dist.",
                             "actor.")) for n in names), names
    assert not any(n.startswith(("rssm.img_out", "rssm.img_dist")) for n in names)   # prior head unused
    every = {n for n, _ in policy.named_parameters()}
    assert names == every - {n for n in every if n.startswith(("rssm.img_out", "rssm.img_dist"))}
    tpc = Policy(dataclasses.replace(cfg.model, rssm=dataclasses.replace(cfg.model.rssm, posterior="embed")), 2)
    assert any(n.startswith("rssm.img_dist") for n in export_policy(tpc))         # needs prior std


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_round_trip_gives_identical_policy_outputs(cfg, dtype):
    torch.manual_seed(0)
    src = Policy(cfg.model, 2)
    tensors = export_policy(src, dtype)
    assert all(v.dtype == np.dtype(dtype) for v in tensors.values())
    torch.manual_seed(1)
    dst = Policy(cfg.model, 2)
    obs = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    import_policy(dst, tensors, fingerprint(cfg.model, 2))
    if dtype == "float16":     # the reference for fp16 is the source rounded to fp16
        with torch.no_grad():
            for n, p in src.edge_tensors().items():
                p.copy_(p.half().float())
    a_src, h_src = _run(src, obs, 7)
    a_dst, h_dst = _run(dst, obs, 7)
    np.testing.assert_array_equal(a_src, a_dst)
    np.testing.assert_array_equal(h_src, h_dst)


def test_fingerprint_depends_on_architecture_only(cfg):
    fp = fingerprint(cfg.model, 2)
    assert fp == fingerprint(load_config("debug").model, 2)
    assert fp != fingerprint(cfg.model, 3)
    assert fp != fingerprint(replace_path(cfg, "model.rssm.deter", 17).model, 2)
    assert fp != fingerprint(replace_path(cfg, "model.actor.min_std", 0.2).model, 2)
    assert fp == fingerprint(replace_path(cfg, "model.actor.mode_samples", 9).model, 2)   # not architecture
    assert fp == fingerprint(replace_path(cfg, "model.critic.units", 9).model, 2)         # not on the edge


def test_import_refuses_mismatches_and_changes_nothing(cfg):
    torch.manual_seed(0)
    other_cfg = replace_path(cfg, "model.rssm.deter", 24)
    other = Policy(other_cfg.model, 2)
    dst = Policy(cfg.model, 2)
    before = {n: p.clone() for n, p in dst.state_dict().items()}
    expected, got = fingerprint(cfg.model, 2), fingerprint(other_cfg.model, 2)
    with pytest.raises(WeightsMismatch) as err:
        import_policy(dst, export_policy(other), got)
    assert expected in str(err.value) and got in str(err.value)
    good = export_policy(Policy(cfg.model, 2))
    wrong_shape = dict(good, **{"actor.mean.bias": np.zeros(5, np.float16)})
    with pytest.raises(WeightsMismatch, match=r"actor.mean.bias: expected shape \(2,\), got \(5,\)"):
        import_policy(dst, wrong_shape, expected)
    missing = {k: v for k, v in good.items() if k != "rssm.gru.layer.weight"}
    with pytest.raises(WeightsMismatch, match="missing.*rssm.gru.layer.weight"):
        import_policy(dst, missing, expected)
    nan = dict(good, **{"actor.mean.bias": np.full(2, np.nan, np.float16)})
    with pytest.raises(WeightsMismatch, match="NaN"):
        import_policy(dst, nan, expected)
    for n, p in dst.state_dict().items():
        assert torch.equal(p, before[n]), n


def test_int8_weights_are_per_row_quantized_and_act_like_the_source(cfg):
    torch.manual_seed(0)
    src = Policy(cfg.model, 2)
    tensors = export_policy(src, "int8")
    params = src.edge_tensors()
    for name, p in params.items():
        w = p.detach().numpy()
        if w.ndim >= 2:
            q, scale = tensors[name], tensors[name + ":scale"]
            assert q.dtype == np.int8 and scale.dtype == np.float32 and scale.shape == (w.shape[0],)
            assert q.min() >= -127
            err = np.abs(q.astype(np.float32) * scale.reshape(-1, *[1] * (w.ndim - 1)) - w)
            assert (err <= scale.reshape(-1, *[1] * (w.ndim - 1)) / 2 + 1e-7).all(), name
        else:
            assert tensors[name].dtype == np.float16
    f16 = sum(v.nbytes for v in export_policy(src, "float16").values())
    assert sum(v.nbytes for v in tensors.values()) < 0.6 * f16          # about half of float16
    dst = Policy(cfg.model, 2)
    import_policy(dst, tensors, fingerprint(cfg.model, 2))
    obs = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    a_src, h_src = _run(src, obs, 7)
    a_dst, h_dst = _run(dst, obs, 7)
    np.testing.assert_allclose(a_dst, a_src, atol=0.05)
    np.testing.assert_allclose(h_dst, h_src, atol=0.05)


def test_int8_import_refuses_a_missing_or_orphan_scale(cfg):
    good = export_policy(Policy(cfg.model, 2), "int8")
    dst = Policy(cfg.model, 2)
    fp = fingerprint(cfg.model, 2)
    name = next(n for n, v in good.items() if v.dtype == np.int8)
    with pytest.raises(WeightsMismatch, match=f"{name}: int8 without its scale"):
        import_policy(dst, {k: v for k, v in good.items() if k != name + ":scale"}, fp)
    with pytest.raises(WeightsMismatch, match="scales without their tensor"):
        import_policy(dst, dict(good, **{"nothing:scale": np.ones(3, np.float32)}), fp)


def test_deltas_of_exported_policies_rebuild_what_import_loads(cfg):
    """A lossless delta between two exports rebuilds the second bit for bit; a quantized one stays
    within its tolerance of the float32 source and acts like it."""
    torch.manual_seed(0)
    src = Policy(cfg.model, 2)
    before = export_policy(src, "float16")
    with torch.no_grad():
        for p in src.parameters():
            p.add_(torch.randn_like(p) * 3e-3)
    after, target = export_policy(src, "float16"), export_policy(src, "float32")
    fp = fingerprint(cfg.model, 2)
    for entries, want in ((lossless_delta(before, after), after), quantized_delta(before, target, 0.02)):
        msg = PolicyDelta("run", 2, 1, fp, "float16", 10, 0, tensor_digest(want), entries)
        rebuilt = apply_delta(before, 1, decode(encode(msg), expect=PolicyDelta))
        assert all(rebuilt[k].tobytes() == want[k].tobytes() for k in want)
        dst = Policy(cfg.model, 2)
        import_policy(dst, rebuilt, fp)
        assert delta_error(rebuilt, target, 0.02) <= 1.0
    obs = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    a_src, _ = _run(src, obs, 7)
    a_dst, _ = _run(dst, obs, 7)
    np.testing.assert_allclose(a_dst, a_src, atol=0.1)
