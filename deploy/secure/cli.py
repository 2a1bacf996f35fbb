"""selfdreamer-secure: make and inspect the certificates and keys of a SelfDreamer deployment.

    selfdreamer-secure init DIR --edges edge-1,edge-2 [--host NAME ...] [--days N]
    selfdreamer-secure add-edge DIR EDGE_ID [--days N]
    selfdreamer-secure revoke DIR EDGE_ID [--reason TEXT]
    selfdreamer-secure revoke DIR --weights-key [--reason TEXT]
    selfdreamer-secure show DIR

init makes a CA (DIR/ca.pem, DIR/ca.key) and one folder per machine: DIR/cloud (the router and
learner: TLS certificate, the weights-signing key, the list of edges), DIR/edges/<id> (one per
robot) and DIR/dashboard (read-only). Copy each folder to its machine; DIR/ca.key stays here.
revoke lists an edge's certificates in DIR/cloud/revoked.json (copied into every folder) and moves
DIR/edges/<id> to DIR/revoked/; a cloud or router reading DIR/cloud applies it within seconds.
Certificates and keys are never overwritten (revoke --weights-key replaces the weights key pair).
Errors: exit status 2 and one line on stderr.
"""
from __future__ import annotations

import argparse
import os
import sys

from . import pki

PROG = "selfdreamer-secure"


class _Parser(argparse.ArgumentParser):
    def error(self, message):                      # usage errors: exit 2, short
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: {message}\n")


def _days(text: str) -> int:
    try:
        return pki.check_days(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of days, got {text!r}") from None
    except pki.IdentityError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--days: ")) from None


def parser() -> argparse.ArgumentParser:
    ap = _Parser(prog=PROG, description=__doc__.splitlines()[0],
                 epilog="Run '%(prog)s COMMAND --help' for a command's options.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    p = sub.add_parser("init", help="make the CA and the cloud, edge and dashboard folders",
                       description="Make DIR/ca.pem, DIR/ca.key and the folders DIR/cloud, DIR/edges/<id>, "
                                   "DIR/dashboard. Refuses a DIR that already holds ca.pem.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--edges", required=True, metavar="ID,ID,...",
                   help="comma-separated edge ids (A-Z a-z 0-9 . _ -, first a letter or digit)")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a name or IP address the edges use to reach the cloud's router (repeat it; "
                        "default: localhost and 127.0.0.1)")
    p.add_argument("--days", type=_days, default=pki.DEFAULT_DAYS, metavar="N",
                   help=f"validity of every certificate (default {pki.DEFAULT_DAYS})")
    p = sub.add_parser("add-edge", help="issue one more edge with the existing CA",
                       description="Make DIR/edges/EDGE_ID/ and DIR/cloud/edges/EDGE_ID.pem with DIR/ca.key.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("edge_id", metavar="EDGE_ID")
    p.add_argument("--days", type=_days, default=pki.DEFAULT_DAYS, metavar="N",
                   help=f"validity of the certificate (default {pki.DEFAULT_DAYS}, never past the CA's)")
    p = sub.add_parser("revoke", help="revoke an edge's certificate (or the weights key)",
                       description="Add EDGE_ID's certificates to DIR/cloud/revoked.json (and a copy in every "
                                   "identity folder), remove DIR/cloud/edges/EDGE_ID.pem and move DIR/edges/EDGE_ID "
                                   "to DIR/revoked/. A cloud or router reading DIR/cloud stops admitting it within "
                                   "10 s; `add-edge DIR EDGE_ID` then issues a new certificate. With --weights-key: "
                                   "revoke the weights signing key and make a new pair (restart the cloud and "
                                   "the edges with the new files).")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("edge_id", metavar="EDGE_ID", nargs="?", default="")
    p.add_argument("--weights-key", action="store_true", help="revoke the weights signing key and make a new one")
    p.add_argument("--reason", default="", metavar="TEXT", help="recorded in the list (e.g. 'stolen')")
    p = sub.add_parser("show", help="list the certificates, their expiry and fingerprints",
                       description="List every certificate of DIR with its expiry, days left and fingerprint.")
    p.add_argument("dir", metavar="DIR")
    return ap


def _init(args) -> int:
    edges = [e.strip() for e in args.edges.split(",") if e.strip()]
    hosts = [h for value in args.host for h in value.split(",") if h.strip()]
    created = pki.init_bundle(args.dir, edges, hosts=hosts, days=args.days)
    d = args.dir
    print(f"created {len(created)} files in {d} (certificates valid for {args.days} days)")
    print(f"  {os.path.join(d, 'cloud')}      -> the cloud machine (router, learner)")
    for edge in edges:
        print(f"  {os.path.join(d, 'edges', edge)} -> the robot {edge}")
    print(f"  {os.path.join(d, 'dashboard')}  -> the dashboard (read-only)")
    print(f"  {os.path.join(d, pki.CA_KEY)}     stays here (add-edge needs it); keep it secret")
    return 0


def _add_edge(args) -> int:
    pki.add_edge(args.dir, args.edge_id, days=args.days)
    bundle = os.path.join(args.dir, "edges", args.edge_id)
    public = os.path.join(args.dir, pki.CLOUD, "edges", f"{args.edge_id}.pem")
    print(f"created {bundle} and {public}")
    print(f"copy {bundle} to the robot {args.edge_id} and {public} to the cloud's edges folder: a running "
          "cloud (or router) admits it within 10 s, no restart needed")
    return 0


def _revoke(args) -> int:
    d = args.dir
    if args.weights_key == bool(args.edge_id):
        raise pki.PkiError("revoke: give an EDGE_ID or --weights-key (one of them)")
    if args.weights_key:
        old, new, changed = pki.rotate_weights_key(d, args.reason)
        print(f"revoked weights key {old}; the new one is {new} ({len(changed)} files written)")
        print(f"copy {os.path.join(d, pki.CLOUD)} ({pki.SIGNING}, {pki.VERIFY}, revoked.json) to the cloud and "
              f"restart it (it signs with the key it read at start); copy {pki.VERIFY} and revoked.json of "
              f"{os.path.join(d, 'edges', '<id>')} to each robot: a running edge refuses weights signed by "
              f"{old} as soon as its revoked.json has it, and takes the new key when restarted")
        return 0
    entries, changed = pki.revoke(d, args.edge_id, args.reason)
    for e in entries:
        print(f"revoked {e['name']}: certificate {e['common_name']} (sha256 {e['sha256'][:16]}..., serial {e['serial']})")
    if not entries:
        print(f"{args.edge_id}: its certificates were revoked already")
    print(f"wrote {pki.list_path(d)} (and a copy in every identity folder); moved the edge's folder to "
          f"{os.path.join(d, 'revoked')}")
    print(f"copy {pki.list_path(d)} to the cloud's folder (and to every router's): it stops admitting "
          f"{args.edge_id} within 10 s, no restart needed. Then `{PROG} add-edge {d} {args.edge_id}` issues "
          "a new certificate; the revoked one stays refused")
    return 0


def _show(args) -> int:
    report = pki.inspect(args.dir)
    head = ("ROLE", "NAME", "NOT AFTER", "DAYS", "SHA256", "FILE", "NOTE")
    lines = [(r.role, r.name, r.not_after.date().isoformat(), str(r.days_left), r.fingerprint, r.path,
              "; ".join(r.notes)) for r in report.rows]
    widths = [max(len(x[i]) for x in (head, *lines)) for i in range(len(head))]
    for cols in (head, *lines):
        cells = [c.rjust(w) if i == 3 else c.ljust(w) for i, (c, w) in enumerate(zip(cols, widths))]
        print("  ".join(cells).rstrip())
    if report.weights_key_id:
        print(f"weights key id: {report.weights_key_id}  ({report.weights_path})")
    else:
        print(f"weights key id: none ({os.path.join(args.dir, pki.CLOUD, pki.VERIFY)} missing)")
    for e in report.revoked.certificates:
        print(f"revoked: {e['name']}  {e['common_name']}  sha256 {e['sha256'][:16]}  on {e.get('revoked_at', '')[:10]}"
              + (f"  ({e['reason']})" if e.get("reason") else ""))
    for e in report.revoked.weights_keys:
        print(f"revoked: weights key {e['key_id']}  on {e.get('revoked_at', '')[:10]}"
              + (f"  ({e['reason']})" if e.get("reason") else ""))
    if report.problems():
        print(f"{report.problems()} certificate(s) need attention (see NOTE)")
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        return {"init": _init, "add-edge": _add_edge, "revoke": _revoke, "show": _show}[args.command](args)
    except (pki.IdentityError, pki.RevocationError) as exc:
        msg = str(exc)
    except OSError as exc:                          # anything the checks above did not name
        where = f"{exc.filename}: " if exc.filename else ""
        msg = f"{where}{exc.strerror or exc}"
    except KeyboardInterrupt:
        return 130
    print(f"{PROG}: {msg}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
