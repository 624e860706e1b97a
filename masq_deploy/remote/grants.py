"""Who may do what on the operator link: a grants file of robot ids per user, as zenoh's access control.

A grants file on the robot's listener refuses everything except what lets each granted user (by user name or
client certificate common name) watch and command the robot ids it is granted.
"""

from __future__ import annotations

from pathlib import Path

from masq_deploy.config_schema import read_toml
from masq_deploy.errors import ConfigError
from masq_deploy.remote.messages import check_name


def read_grants(path: Path) -> dict[str, tuple[str, ...]]:
    """Read a grants file: which robot ids each zenoh user may watch and command.

    The file is TOML with one table::

        [grants]
        alice = ["go2-a", "go2-b"]   # a user of the credentials file, or a client certificate's common name
        bob = ["go2-b"]

    Returns:
        User name -> robot ids.

    Raises:
        ConfigError: Unreadable, not TOML, another key than ``[grants]``, a user name that is not one, or a value
            that is not a non-empty list of robot ids.
    """
    if not Path(path).is_file():
        raise ConfigError(f"{path}: the grants file given by --zenoh-grants does not exist")
    data = read_toml(path)
    extra = sorted(set(data) - {"grants"})
    if extra:
        raise ConfigError(f"{path}: unknown key {extra[0]!r}; expected only a [grants] table of user = [robot ids]")
    table = data.get("grants")
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"{path}: expected a [grants] table with a line user = [robot ids] per operator")
    out: dict[str, tuple[str, ...]] = {}
    for user, ids in table.items():
        if not user or ":" in user or user != user.strip() or any(c.isspace() for c in user):
            raise ConfigError(f"{path}: grants.{user!r}: expected a user name (no spaces, no ':')")
        if not isinstance(ids, list) or not ids or not all(isinstance(x, str) for x in ids):
            raise ConfigError(f"{path}: grants.{user}: expected a non-empty list of robot ids, e.g. [\"go2\"]")
        for i, rid in enumerate(ids):
            try:
                check_name(rid, "robot id")
            except ConfigError as exc:
                raise ConfigError(f"{path}: grants.{user}[{i}]: {exc}") from None
        out[user] = tuple(dict.fromkeys(ids))
    return out


#: What a granted user may do on one robot's keys, and no more: (rule name, flow as this session sees it, zenoh
#: message kinds, key under ``masq/<robot_id>/``). Found by trial against zenoh 1.10: each one is needed.
_ACL_RULES = (
    ("commands", "ingress", ["put"], "cmd/**"),
    # An operator's declared publishers send only once they know of a matching subscriber.
    ("commands-subscription", "egress", ["declare_subscriber"], "cmd/**"),
    ("telemetry", "egress", ["put"], "telemetry/**"),
    ("telemetry-subscription", "ingress", ["declare_subscriber"], "telemetry/**"),
    ("operator-token", "ingress", ["liveliness_token"], "operator/*"),
    ("robot-token", "egress", ["liveliness_token"], "robot"),
    ("robot-token-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], "robot"),
)


def access_control(grants: dict[str, tuple[str, ...]]) -> dict:
    """Zenoh's ``access_control`` section for ``grants``: deny by default; allow each user (by user name, or by
    client certificate common name) what watching and commanding its robots takes, on those robots' keys only."""
    robots = sorted({rid for ids in grants.values() for rid in ids})
    rules = [
        {
            "id": f"{rid}:{name}",
            "permission": "allow",
            "flows": [flow],
            "messages": list(messages),
            "key_exprs": [f"masq/{rid}/{key}"],
        }
        for rid in robots
        for name, flow, messages, key in _ACL_RULES
    ]
    subjects, policies = [], []
    for user, ids in grants.items():
        subjects += [{"id": f"user:{user}", "usernames": [user]}, {"id": f"cert:{user}", "cert_common_names": [user]}]
        policies.append({
            "id": f"grant:{user}",
            "rules": [f"{rid}:{name}" for rid in ids for name, *_ in _ACL_RULES],
            "subjects": [f"user:{user}", f"cert:{user}"],
        })
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
