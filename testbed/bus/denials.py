"""What a run's Zenoh router refused, read from its own log (``testbed router --log-denials``).

Zenoh 1.10 has no counter of denials: its log has one ``Msg intercepted!`` line (the routing
interceptor, trace) per message its ACL drops, and one ``UsrPwd extension`` line (the transport's
accept, debug) per handshake refused for missing or wrong credentials. ``DENIALS_LOG`` turns on just
those two sources; ``count_denials`` reads them back. The log names neither the user nor the key of
a denial at that level (docs/security.md). Pure text in, counts out: no Zenoh here.
"""

from __future__ import annotations

import re

# the RUST_LOG filter of a router started with --log-denials
DENIALS_LOG = ("warn,zenoh::net::routing::interceptor=trace,zenoh::net::routing::interceptor::access_control=off,"
               "zenoh_transport::unicast::establishment::accept=debug")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_INTERCEPTED = "zenoh::net::routing::interceptor: Msg intercepted!"
_REFUSED = re.compile(r"establishment::accept: UsrPwd extension - (.*?)(?: at /|\.?$)")


def count_denials(log_text: str) -> dict:
    """What the router's log (``log_denials``) says it refused: ``denied_messages`` (publications,
    declarations and queries its ACL dropped) and ``refused_sessions`` (handshakes without valid
    credentials; a client retries, so one intruder may count several), with the reasons."""
    denied, reasons = 0, {}
    for line in _ANSI.sub("", log_text).splitlines():
        if _INTERCEPTED in line:
            denied += 1
        elif (m := _REFUSED.search(line)) is not None:
            why = m.group(1).strip().rstrip(".")
            reasons[why] = reasons.get(why, 0) + 1
    return {"denied_messages": denied, "refused_sessions": sum(reasons.values()), "refused_reasons": reasons}
