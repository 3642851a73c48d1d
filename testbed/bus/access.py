"""Who may publish what in a run: the Zenoh access-control list (ACL) and the users it names.

Zenoh's router enforces the ACL (``testbed router --acl FILE``) on authenticated sessions
(``--auth-file``: one ``user:password`` line per process). The trust model of the testbed:

* only the channel (and the coordinator, which hands out the sensor readings when the channel is
  lost) publishes what reaches a vehicle: ``rx/**``, ``sensor/**``, ``channel/stats``; a shard of
  a sharded channel (``channel-<i>``, an extra user of the run) only its own receivers' ``rx``,
  ``sensor``, ``state`` and ``truth`` (those of the ghost of a lost one: ``shard_keys``) and
  ``channel/stats``;
* only vehicle ``<id>`` publishes its beacons ``tx/<id>`` and its true state ``truth/<id>`` (and,
  with a sharded channel, the shard that steps its ghost once it is lost); its
  ``state/<id>`` too, and the channel and the coordinator (which step a lost vehicle as a ghost);
  this testbed's vehicles send the three in one ``step/<id>``, which only vehicle ``<id>`` publishes (its
  receivers take each part as if it came on its own key: a part naming another vehicle is dropped);
* only the coordinator publishes ``start``, ``ctl``, ``summary`` and ``events``;
* each process declares only its own liveliness token ``alive/<name>``; the recorder (and the
  launcher of ``testbed run``) publishes nothing.

The list denies by default and allows each user exactly its own keys. (Denying the keys a user must
not publish is not enough: Zenoh applies a rule only when the rule's key expression contains the
message's, so a put on a wildcard such as ``v2x/<run>/*/cav2`` or ``v2x/<run>/**`` matched no deny
rule and reached every subscriber of the keys under it.) Everyone may subscribe (and query
liveliness) under ``v2x/<run>/**`` and be sent what is published there.
"""

from __future__ import annotations

from testbed.bus import keys
from testbed.bus.keys import CHANNEL, COORDINATOR, RECORDER

PROCESSES = (COORDINATOR, CHANNEL, RECORDER)
_DATA = ["put", "delete"]
_TOKEN = ["liveliness_token"]


def users(vehicle_ids: list[str]) -> list[str]:
    """One user per process of the run: the three services, then the vehicles by id."""
    clash = sorted(set(PROCESSES) & set(vehicle_ids))
    if clash:
        raise ValueError(f"vehicle id(s) {clash} are also process names: rename the vehicle(s)")
    return [*PROCESSES, *vehicle_ids]


def allowed_keys(user: str, run_id: str, vehicle_ids: list[str]) -> list[str]:
    """The key expressions ``user`` may publish (put/delete) in run ``run_id``."""
    if user in vehicle_ids:
        return [keys.tx(run_id, user), keys.truth(run_id, user), keys.state(run_id, user), keys.step(run_id, user)]
    if user == CHANNEL:
        return [keys.rx(run_id), keys.sensor(run_id), keys.stats(run_id), keys.state(run_id)]
    if user == COORDINATOR:
        return [keys.rx(run_id), keys.sensor(run_id), keys.state(run_id), keys.start(run_id), keys.ctl(run_id),
                keys.summary(run_id), keys.events(run_id)]
    return []  # the recorder


def shard_keys(run_id: str, receivers: tuple[str, ...]) -> list[str]:
    """What channel shard owning ``receivers`` may publish: their ``rx`` and ``sensor``, the
    ``state`` and ``truth`` of a ghost it steps for one of them (a lost vehicle) and ``channel/stats``."""
    out = [keys.stats(run_id)]
    for vid in receivers:
        out += [keys.rx(run_id, vid), keys.sensor(run_id, vid), keys.state(run_id, vid), keys.truth(run_id, vid)]
    return out


def acl(run_id: str, vehicle_ids: list[str], *, extra_users: tuple[str, ...] = (),
        shards: dict[str, tuple[str, ...]] | None = None) -> dict:
    """Zenoh's ``access_control`` object for the run. ``extra_users`` (e.g. ``launcher``: the
    ``testbed run`` that hosts the router and waits for the processes) may observe and declare their
    own token, and publish nothing, unless ``shards`` names one as a channel shard
    (``{name: its receivers}``): it may publish its ``shard_keys``."""
    everyone = [*users(vehicle_ids), *extra_users]
    every_key = [keys.everything(run_id)]
    rules = [
        {"id": "observe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": every_key},
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": [*_DATA, *_TOKEN],
         "key_exprs": every_key},
    ]
    policies = []
    for user in everyone:
        mine = ["observe", "receive", f"token-{user}"]
        rules.append({"id": f"token-{user}", "permission": "allow", "flows": ["ingress"], "messages": _TOKEN,
                      "key_exprs": [keys.alive(run_id, user)]})
        publish = shard_keys(run_id, shards[user]) if user in (shards or {}) else \
            allowed_keys(user, run_id, vehicle_ids)
        if publish:
            rules.append({"id": f"publish-{user}", "permission": "allow", "flows": ["ingress"], "messages": _DATA,
                          "key_exprs": publish})
            mine.append(f"publish-{user}")
        policies.append({"rules": mine, "subjects": [f"user-{user}"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": f"user-{user}", "usernames": [user]} for user in everyone],
        "policies": policies,
    }
