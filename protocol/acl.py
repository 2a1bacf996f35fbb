"""Who may do what on the network: the router's Zenoh `access_control` block, from the identities.

    acl = access_control(edges={"edge-1": ["edge-1@5f0c1d2e3a4b5c6d"]}, readers={"dashboard": [...]},
                         cloud=["cloud@0a1b2c3d4e5f6071"])            # a plain dict
    SessionSpec(mode="router", ..., access_control=json.dumps(acl))

Zenoh (1.x) enforces it in the router, per link, matching the peer's TLS certificate common name
(`cert_common_names`, so it needs mTLS). "ingress" is what the router takes from that peer,
"egress" what it forwards to it. Default deny: anything not granted below is dropped, including
the declarations a subscriber or queryable needs to receive anything at all.

Each identity's rules are scoped by its name (the edge id); its subject lists the exact common
names admitted under that name. With `selfdreamer-secure` a common name is `<name>@<tag>`, one
per issued certificate (common/identity.py), so the subject names exactly the certificates the
cloud pinned: a revoked or replaced certificate of the same edge matches nobody. A plain list of
names (`edges=["edge-1"]`) means common name = name (certificates from before the tags).

| identity       | may                                                                            |
|----------------|--------------------------------------------------------------------------------|
| edge E         | query `ingest/E` (and get the replies); put `stats/edge/E` and `eval/result/E`; |
|                | declare the liveliness token `alive/E`; subscribe to `weights`, `eval/request`, |
|                | `stats/cloud`; query `weights/latest`                                          |
| `cloud`        | everything under `selfdreamer/**` (the learner when the router is apart, and    |
|                | routers of a mesh, which hold the cloud's certificate)                         |
| reader R       | subscribe to and query `stats/**`; watch and query liveliness `alive/*`         |

The cloud's own session inside its embedded router is local and needs no rule. Every key is
written for any run (`selfdreamer/*/...`): the edge's certificate, not the run, is what is scoped.
The table is the README's permission matrix; tests/test_secure.py checks it against a real router.
"""
from __future__ import annotations

from . import keys

CLOUD = "cloud"                       # the cloud's (and routers') certificate common name
EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def _any_run(*parts: str) -> str:
    return "/".join((keys.PREFIX, "*", *parts))


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": key_exprs}


def edge_rules(edge: str) -> list[dict]:
    """What one edge may do (and be sent), and nothing more."""
    keys.check_id("edge_id", edge)
    own_ingest = _any_run("ingest", edge)
    own_puts = [_any_run("stats", "edge", edge), _any_run("eval", "result", edge)]
    downlink = [_any_run("weights"), _any_run("eval", "request"),
                _any_run("stats", "cloud")]
    latest = _any_run("weights", "latest")
    p = f"edge:{edge}:"
    return [
        _rule(p + "ingest", "ingress", ["query"], [own_ingest]),
        _rule(p + "ingest-ack", "egress", ["reply"], [own_ingest]),
        # a querier routes only to queryables it was told of, so the cloud's declaration of
        # `ingest/*` (wider than the edge's own key) must reach it
        _rule(p + "ingest-queryable", "egress", ["declare_queryable"], [_any_run("ingest", "*")]),
        _rule(p + "publish", "ingress", ["put"], own_puts),
        _rule(p + "alive", "ingress", ["liveliness_token"], [_any_run("alive", edge)]),
        _rule(p + "subscribe", "ingress", ["declare_subscriber"], downlink),
        _rule(p + "receive", "egress", ["put"], downlink),
        _rule(p + "latest", "ingress", ["query"], [latest]),
        _rule(p + "latest-reply", "egress", ["reply", "declare_queryable"], [latest]),
    ]


def reader_rules(reader: str) -> list[dict]:
    """A read-only observer (the dashboard, the probe): statistics and presence."""
    stats, alive = _any_run("stats", "**"), _any_run("alive", "*")
    p = f"reader:{reader}:"
    return [
        _rule(p + "subscribe", "ingress", ["declare_subscriber", "query"], [stats]),
        _rule(p + "receive", "egress", ["put", "reply"], [stats]),
        _rule(p + "presence", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [alive]),
        _rule(p + "presence-in", "egress", ["liveliness_token", "reply"], [alive]),
    ]


def cloud_rules() -> list[dict]:
    every = [_any_run("**")]
    return [_rule("cloud:in", "ingress", EVERY_MESSAGE, every),
            _rule("cloud:out", "egress", EVERY_MESSAGE, every)]


def _by_name(names) -> dict[str, list[str]]:
    """{name: [common names]} from a mapping, or from plain names (each its own common name)."""
    if isinstance(names, dict):
        return {name: sorted(set(cns)) for name, cns in sorted(names.items())}
    return {name: [name] for name in sorted(set(names))}


def access_control(edges, readers=(), cloud=(CLOUD,)) -> dict:
    """The `access_control` config of a router: default deny, one subject per identity.

    `edges`, `readers`: names, or {name: [admitted certificate common names]}; `cloud`: the
    common names of the cloud (and of routers holding its identity)."""
    edges, readers, cloud = _by_name(edges), _by_name(readers), sorted(set(cloud))
    for name in (*edges, *readers):
        if name == CLOUD:
            raise ValueError(f"identity {name!r}: reserved for the cloud")
    if not cloud:
        raise ValueError("cloud: the cloud's common name is needed")
    subjects = [{"id": "cloud", "cert_common_names": cloud}]
    policies = [{"id": "cloud", "subjects": ["cloud"], "rules": [r["id"] for r in cloud_rules()]}]
    rules = cloud_rules()
    for kind, names, make in (("edge", edges, edge_rules), ("reader", readers, reader_rules)):
        for name, cns in names.items():
            if not cns:
                continue                           # nothing admitted under this name: no subject at all
            sid = f"{kind}:{name}"
            own = make(name)
            rules += own
            subjects.append({"id": sid, "cert_common_names": cns})
            policies.append({"id": sid, "subjects": [sid], "rules": [r["id"] for r in own]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
