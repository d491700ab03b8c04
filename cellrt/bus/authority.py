"""Who may do what on a cell's bus: one identity per node, one role per identity.

The role table below is the one place that says which node publishes which keys, serves which
command key, sends commands to whom and holds which liveliness token. It becomes zenoh
`access_control` rules on the router (deny by default, allow rules only), with the subjects
matched by user name (the default one-host bus) or by certificate CN (a TLS cell:
plans/cell-tls.json5 carries the same rules, checked against this table by the tests).

The default one-host bus (`CellCredentials`): the launcher (`cellrt dry-run`, `run`, `resume`,
`fake-cell up`) makes a fresh password for every node it will start, in a private runtime
directory (0700, files 0600), and starts every process with its own bus config file from there;
the router admits only those user/password pairs (zenoh's usrpwd authentication). A process
nobody configured cannot open a session at all. `cellrt ctl` and `cellrt live` find the running
cell's directory through `find_config` (docs/security.md: the layout).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellrt import topics
from cellrt.errors import BadInput, BusError
from cellrt.jobfile import process_alive as _alive

RUNTIME_DIR_ENV = "CELLRT_RUNTIME_DIR"
INDEX = "cell.json"
PASSWORDS = "passwords"


@dataclass(frozen=True)
class Role:
    """What one identity may do; every key is relative to `cell/<cell_id>/`."""

    publish: tuple[str, ...] = ()  # puts
    serve: tuple[str, ...] = ()  # declare a queryable on, and reply on
    command: tuple[str, ...] = ()  # send queries to
    token: bool = True  # hold the liveliness token alive/<node>
    listen: bool = True  # subscribe to the cell, watch and query liveliness
    watch: bool = False  # only query and watch liveliness (who is alive), nothing else


def _device(node: str, *streams: str) -> Role:
    # The fake devices ask the fake world (plant) what happens; real drivers never use that key.
    return Role(publish=(*(f"{node}/{s}" for s in streams), f"{node}/{topics.FAULT_NAME}",
                         f"{node}/{topics.HEARTBEAT_NAME}"),
                serve=(f"{node}/cmd",), command=("plant/cmd",))


ROLES: dict[str, Role] = {
    # Only the runtime commands the devices and speaks for the job; it also publishes the toolpath
    # the arm is about to run (on the arm's topic, so a view of the arm shows it).
    topics.RUNTIME: Role(publish=("runtime/**", "arm/toolpath"),
                         command=tuple(f"{d}/cmd" for d in topics.DRIVERS)),
    topics.RECORDER: Role(publish=("recorder/**",)),
    # The operator only asks (pause, resume, abort) and looks who is alive; it hears nothing.
    topics.OPERATOR: Role(publish=("operator/request",), token=False, listen=False, watch=True),
    topics.ARM: _device(topics.ARM, "state"),
    topics.VICON: _device(topics.VICON, "frame", "snapshot"),
    topics.GRIPPER: _device(topics.GRIPPER, "state"),
    "plant": Role(publish=("plant/**",), serve=("plant/cmd",)),
    # The protocol-level fake controllers (fakes/protocol_cell.py) only ask the fake world.
    "ur-controller": Role(command=("plant/cmd",), token=False, listen=False),
    "vicon-server": Role(command=("plant/cmd",), token=False, listen=False),
    # The launcher waits for the nodes it started to come up.
    "launcher": Role(token=False, listen=False, watch=True),
    # `cellrt live`: a read-only view.
    "viewer": Role(token=False),
}


def fake_campaign_roles() -> dict[str, Role]:
    """The table of a campaign on the fake cell: the runtime also asks the fake world for a fresh
    coupon before each part (cellrt/sequence.py), standing in for the operator who loads one on the
    cell. Only this launcher's own bus gets the extra rule; the cell's table stays as above."""
    rt = ROLES[topics.RUNTIME]
    return {**ROLES, topics.RUNTIME: Role(publish=rt.publish, command=(*rt.command, "plant/cmd"))}


def access_control(cell_id: str, roles: dict[str, Role] | None = None, subject_key: str = "usernames") -> dict[str, Any]:
    """zenoh `access_control` for the router: each identity gets exactly its role."""
    roles = ROLES if roles is None else roles
    root = f"cell/{topics.check_cell_id(cell_id)}"

    def keys(rel: tuple[str, ...]) -> list[str]:
        return [f"{root}/{k}" for k in rel]

    rules: list[dict[str, Any]] = [
        # What the router may deliver to a member: only what it subscribed to or asked for reaches it.
        # Subscriber declarations too: a zenoh publisher sends only while it knows of a subscriber
        # (without them every put after the first is dropped at the publisher).
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "query", "reply", "declare_queryable", "declare_subscriber", "liveliness_token"],
         "key_exprs": [f"{root}/**"]},
        {"id": "listen", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{root}/**"]},
        {"id": "watch", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query"], "key_exprs": [f"{root}/alive/*"]},
    ]
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    for node, role in roles.items():
        own: list[str] = []
        # A node's own rules: what it may put, serve, ask and announce, each on its own keys only.
        grants = (("publish", ["put"], keys(role.publish)),
                  ("serve", ["declare_queryable", "reply"], keys(role.serve)),
                  ("command", ["query"], keys(role.command)),
                  ("token", ["liveliness_token"], [topics.alive_key(cell_id, node)] if role.token else []))
        for what, messages, key_exprs in grants:
            if key_exprs:
                rules.append({"id": f"{node}-{what}", "permission": "allow", "flows": ["ingress"],
                              "messages": messages, "key_exprs": key_exprs})
                own.append(f"{node}-{what}")
        own.append("deliver")
        if role.listen:
            own.append("listen")
        elif role.watch:
            own.append("watch")
        subjects.append({"id": node, subject_key: [node]})
        policies.append({"id": node, "rules": own, "subjects": [node]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --- the default one-host bus: per-node passwords in a private runtime directory ----------------


def runtime_base() -> Path:
    """Where this user's running cells keep their credentials: $CELLRT_RUNTIME_DIR, else
    $XDG_RUNTIME_DIR/cellrt, else /tmp/cellrt-<uid>; made 0700, and refused if anyone else could
    read or replace what is in it."""
    env = os.environ.get(RUNTIME_DIR_ENV)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(env) if env else Path(xdg) / "cellrt" if xdg else Path(tempfile.gettempdir()) / f"cellrt-{os.getuid()}"
    try:
        base.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(base)
    except OSError as e:
        raise BadInput(str(base), f"cannot make the runtime directory: {e.strerror or e}") from None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise BadInput(str(base), f"the runtime directory must be a directory of yours with mode 0700 "
                       f"(it is {stat.filemode(st.st_mode)}, owner uid {st.st_uid})")
    return base


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


@dataclass
class CellCredentials:
    """One running cell's identities: a directory with the router's and every node's bus config."""

    dir: Path
    cell_id: str
    endpoint: str
    nodes: tuple[str, ...]
    _removed: bool = field(default=False, repr=False)

    @classmethod
    def create(cls, cell_id: str, endpoint: str, roles: dict[str, Role] | None = None) -> CellCredentials:
        roles = ROLES if roles is None else roles
        base = runtime_base()
        _remove_stale(base)
        d = Path(tempfile.mkdtemp(prefix=f"{topics.check_cell_id(cell_id)}-", dir=base))  # 0700
        passwords = {node: secrets.token_urlsafe(24) for node in roles}
        # zenoh's usrpwd dictionary: one `user:password` per line.
        _write_private(d / PASSWORDS, "".join(f"{n}:{pw}\n" for n, pw in passwords.items()))
        router = {"router": endpoint, "listen": [endpoint], "zenoh_router": {
            "transport/auth/usrpwd/dictionary_file": PASSWORDS,
            "access_control": access_control(cell_id, roles),
        }}
        _write_private(d / "router.json5", json.dumps(router, indent=1))
        for node, pw in passwords.items():
            cfg = {"router": endpoint, "zenoh_client": {"transport/auth/usrpwd/user": node,
                                                        "transport/auth/usrpwd/password": pw}}
            _write_private(d / f"{node}.json5", json.dumps(cfg, indent=1))
        # Written last: a cell is findable (find_config) only once all of it exists.
        _write_private(d / INDEX, json.dumps({"cell_id": cell_id, "endpoint": endpoint, "pid": os.getpid(),
                                              "created_ns": time.time_ns()}))
        return cls(d, cell_id, endpoint, tuple(roles))

    def config(self, node: str) -> Path:
        if node not in self.nodes:
            raise BusError(f"no identity {node!r} in this cell (known: {', '.join(self.nodes)})")
        return self.dir / f"{node}.json5"

    @property
    def router_config(self) -> Path:
        return self.dir / "router.json5"

    def remove(self) -> None:
        if not self._removed:
            self._removed = True
            shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> CellCredentials:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


def _remove_stale(base: Path) -> None:
    """Directories of launchers that died without cleaning up (SIGKILL): their passwords are dead
    too, but they need not pile up."""
    for index in base.glob(f"*/{INDEX}"):
        with contextlib.suppress(OSError, ValueError):
            if not _alive(int(json.loads(index.read_text()).get("pid", 0))):
                shutil.rmtree(index.parent, ignore_errors=True)


def running_cells(cell_id: str | None = None, endpoint: str | None = None) -> list[tuple[Path, dict[str, Any]]]:
    """The credential directories of this user's cells whose launcher still runs."""
    found = []
    base = runtime_base()
    for index in sorted(base.glob(f"*/{INDEX}")):
        with contextlib.suppress(OSError, ValueError):
            info = json.loads(index.read_text())
            if cell_id is not None and info.get("cell_id") != cell_id:
                continue
            if endpoint is not None and info.get("endpoint") != endpoint:
                continue
            if _alive(int(info.get("pid", 0))):
                found.append((index.parent, info))
    return found


def find_config(node: str, cell_id: str, endpoint: str | None = None) -> Path | None:
    """`node`'s bus config in the running cell `cell_id` (at `endpoint`, when given); None when no
    such cell runs; BadInput when several do and `endpoint` does not say which."""
    cells = running_cells(cell_id, endpoint)
    if not cells:
        return None
    if len(cells) > 1:
        eps = ", ".join(str(info.get("endpoint")) for _, info in cells)
        raise BadInput("--bus", f"{len(cells)} cells {cell_id!r} run here ({eps}): name one with --bus ENDPOINT")
    path = cells[0][0] / f"{node}.json5"
    if not path.is_file():
        raise BusError(f"the running cell {cell_id!r} has no identity {node!r} ({path})")
    return path


if __name__ == "__main__":  # the rules as a TLS cell file carries them: python -m cellrt.bus.authority CELL_ID
    import sys

    print(json.dumps(access_control(sys.argv[1] if len(sys.argv) > 1 else "cell1", subject_key="cert_common_names"),
                     indent=2))
