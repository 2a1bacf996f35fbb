"""The typed seams (protocol/transport_api.py's TransportAPI, common/seams.py): every implementation
has every member of its Protocol, with the Protocol's parameters, so a double or a real part drops in."""
import inspect

from selfdreamer.common import seams
from selfdreamer.protocol.transport_api import HandleAPI, QuerierAPI, TransportAPI


def members(proto) -> dict:
    """name -> function (None for a data member) of a Protocol, its own and nothing of object's."""
    out = {name: None for name in getattr(proto, "__annotations__", {})}
    for name, value in vars(proto).items():
        if inspect.isfunction(value) and not name.startswith("_"):
            out[name] = value
    return out


def parameters(fn) -> list[tuple[str, object]]:
    return [(p.name, p.kind) for p in list(inspect.signature(fn).parameters.values())[1:]]


def conforms(cls, proto, instance_attrs=()) -> list[str]:
    """What `cls` lacks of `proto`: missing members, or methods whose parameters differ."""
    problems = []
    for name, fn in members(proto).items():
        if fn is None:
            if name not in instance_attrs and not hasattr(cls, name):
                problems.append(f"{cls.__name__}.{name} missing")
            continue
        impl = getattr(cls, name, None)
        if impl is None:
            problems.append(f"{cls.__name__}.{name}() missing")
            continue
        want, got = parameters(fn), parameters(impl)
        if got[:len(want)] != want or any(p.default is inspect.Parameter.empty
                                          for p in list(inspect.signature(impl).parameters.values())[1 + len(want):]
                                          if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)):
            problems.append(f"{cls.__name__}.{name}{inspect.signature(impl)} is not {name}{inspect.signature(fn)}")
    return problems


def test_both_transports_implement_the_transport_api():
    from selfdreamer.protocol.testing import FakeTransport, _FakeQuerier
    from selfdreamer.protocol.transport import Querier, Transport
    from selfdreamer.protocol.dispatch import _Handle
    for cls in (Transport, FakeTransport):
        assert not conforms(cls, TransportAPI, instance_attrs=("traffic",)), conforms(cls, TransportAPI, ("traffic",))
    for cls in (Querier, _FakeQuerier):
        assert not conforms(cls, QuerierAPI, instance_attrs=("key", "timeout")), cls
    assert not conforms(_Handle, HandleAPI)


def test_the_fake_is_a_transport_api_at_run_time_too():
    from selfdreamer.protocol.testing import FakeNetwork
    t = FakeNetwork().transport("t")
    try:
        assert isinstance(t, TransportAPI)
        assert isinstance(t.querier("a/b"), QuerierAPI)
        assert isinstance(t.subscribe("a/b", lambda m: None), HandleAPI)
    finally:
        t.close()


def test_the_edge_parts_implement_their_seams():
    from selfdreamer.edge.actor import RandomPolicyOnly
    from selfdreamer.edge.outbox import Outbox
    from selfdreamer.edge.weights import WeightsReceiver
    for cls in (WeightsReceiver, RandomPolicyOnly):
        assert not conforms(cls, seams.WeightsSource), cls
    assert not conforms(Outbox, seams.ChunkSink)
    assert isinstance(RandomPolicyOnly(), seams.WeightsSource)


def test_the_single_process_loop_plugs_into_the_same_seams():
    from selfdreamer.deploy import single
    assert not conforms(single.LearnerWeights, seams.WeightsSource)
    assert not conforms(single.ReplaySink, seams.ChunkSink)


def test_the_cloud_parts_implement_their_seams():
    from selfdreamer.cloud.batchworkers import BatchWorkers
    from selfdreamer.cloud.publisher import WeightsPublisher
    from selfdreamer.cloud.sampler import LocalBatches
    assert not conforms(WeightsPublisher, seams.WeightsSink, instance_attrs=("version",))
    for cls in (LocalBatches, BatchWorkers):
        assert not conforms(cls, seams.BatchSource), conforms(cls, seams.BatchSource)


def test_the_checker_sees_a_part_that_does_not_fit():
    class Wrong:
        def current(self, block):         # an extra required parameter
            return None, -1

    class Missing:
        pass

    assert conforms(Wrong, seams.WeightsSource) and conforms(Missing, seams.WeightsSource)
