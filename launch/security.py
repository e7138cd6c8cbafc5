"""Who may join a run and what each member may say: Zenoh user/password authentication on the hub,
an access-control list (default deny) with one user per role instance, and TLS links across hosts.

The hub (a router) is the only place rules are enforced, so every node of an authenticated run is a
Zenoh *client*: a peer would accept direct links from other peers that the hub never vets.

Roles and their keys (under fleet/<run>/):
- plant: publishes ship/*/state, clock, stats, events; reads ship/*/cmd and events (the launcher's
  acknowledgements); serves and queries scenario; token alive/plant/0; watches alive/**.
- vessel (one user per vessel process, ships G): publishes exactly ship/<i>/cmd, guidance, feedback
  and events for i in G (fleet.topics, no wildcard); reads ship/<i>/state and events; queries
  scenario; tokens alive/vessel/<i>; watches alive/plant/0 and alive/recorder/*.
- recorder: reads fleet/<run>/**; queries scenario; token alive/recorder/0; watches alive/plant/0.
- leader (strategic path following): publishes exactly leader and leader/events (fleet.topics, no
  wildcard; never the run's events); reads ship/*/feedback and events (the plant's run_ended);
  queries scenario; token alive/leader/0; watches alive/**.
- the launcher is the hub's own session: the rules apply to what crosses the hub's links, so it
  needs no user, and nobody else may publish on events but the plant (fault orders and the run's end
  come only from these two).

Secrets never go on a command line: a node reads its credentials from a JSON file named by
`--credentials` or $FLEET_CREDENTIALS, which must be readable by its owner only.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import stat
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from fleet import messages as m
from fleet import topics
from fleet.files import open_regular

CREDENTIALS_ENV = "FLEET_CREDENTIALS"  # path of this node's credentials file (set by the launcher)
DICTIONARY = "dictionary.txt"  # user:password per line, read by the hub
ACL_FILE = "acl.json"  # the hub's access_control section, as JSON
_USER_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789-")


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str


@dataclass(frozen=True)
class Role:
    """One member of a run as the ACL sees it: a user name, a kind, the ships it speaks for."""

    user: str
    kind: str  # "plant" | "recorder" | "vessel"
    ships: tuple[int, ...] = ()


def vessel_user(ships: Sequence[int]) -> str:
    return "vessel-" + "-".join(str(s) for s in ships)


def run_roles(ship_groups: Iterable[Sequence[int]], leader: bool = False) -> list[Role]:
    """The plant, the recorder, the formation leader (strategic path following) and one vessel user
    per group of ships run in one process."""
    return ([Role("plant", "plant"), Role("recorder", "recorder")] + ([Role("leader", "leader")] if leader else [])
            + [Role(vessel_user(g), "vessel", tuple(g)) for g in ship_groups])


def _rules(uid: str, grants: dict[str, list[str]], denied_puts: list[str]) -> list[dict]:
    """ACL rules for one user from what it may do: pub, sub, query, serve, token, watch."""
    spec = {  # grant -> [(messages, flow)]: the declaration comes in, the data goes out, or the reverse
        "pub": [(["put"], "ingress")],
        "sub": [(["declare_subscriber"], "ingress"), (["put"], "egress")],
        "query": [(["query"], "ingress"), (["reply"], "egress")],
        "serve": [(["declare_queryable", "reply"], "ingress"), (["query"], "egress")],
        "token": [(["liveliness_token"], "ingress")],
        "watch": [(["declare_liveliness_subscriber", "liveliness_query"], "ingress"),
                  (["liveliness_token", "reply"], "egress")],
    }
    rules = []
    for grant, keys in grants.items():
        for n, (messages, flow) in enumerate(spec[grant]):
            if keys:
                rules.append({"id": f"{uid}-{grant}-{n}", "messages": messages, "flows": [flow],
                              "permission": "allow", "key_exprs": keys})
    if denied_puts:  # an explicit deny wins over an allow on a wider key expression
        rules.append({"id": f"{uid}-deny", "messages": ["put", "delete"], "flows": ["ingress"],
                      "permission": "deny", "key_exprs": denied_puts})
    return rules


def acl_config(run: str, roles: Iterable[Role]) -> dict:
    """The hub's `access_control` section for one run: default deny, each role exactly its keys."""
    r = f"fleet/{run}"
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for role in roles:
        denied: list[str] = []
        if role.kind == "plant":
            grants = {"pub": [f"{r}/ship/*/state", f"{r}/clock", f"{r}/stats", f"{r}/events"],
                      "sub": [f"{r}/ship/*/cmd", f"{r}/events"], "query": [f"{r}/scenario"],
                      "serve": [f"{r}/scenario"], "token": [f"{r}/alive/plant/0"], "watch": [f"{r}/alive/**"]}
        elif role.kind == "recorder":
            grants = {"sub": [f"{r}/**"], "query": [f"{r}/scenario"], "token": [f"{r}/alive/recorder/0"],
                      "watch": [f"{r}/alive/plant/0"]}
        elif role.kind == "leader":
            grants = {"pub": topics.leader_keys(r), "sub": [f"{r}/ship/*/feedback", f"{r}/events"],
                      "query": [f"{r}/scenario"], "token": [f"{r}/alive/leader/0"], "watch": [f"{r}/alive/**"]}
        elif role.kind == "vessel":
            grants = {"pub": [k for i in role.ships for k in topics.vessel_keys(r, i)],
                      "sub": [f"{r}/ship/{i}/state" for i in role.ships] + [f"{r}/events"],
                      "query": [f"{r}/scenario"], "token": [f"{r}/alive/vessel/{i}" for i in role.ships],
                      "watch": [f"{r}/alive/plant/0", f"{r}/alive/recorder/*", f"{r}/alive/leader/0"]}
            grants["sub"].append(f"{r}/leader")
        else:
            raise ValueError(f"unknown role kind {role.kind!r}")
        uid = role.user
        user_rules = _rules(uid, grants, denied)
        # A publisher or querier sends only once it has been told of a matching subscriber or
        # queryable, whatever key expression that was declared on (the recorder's fleet/<run>/**):
        # every member hears of the declarations; what it may receive is still the egress rules above.
        user_rules.append({"id": f"{uid}-hear-declarations", "flows": ["egress"], "permission": "allow",
                           "messages": ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
                           "key_exprs": [f"{r}/**"]})
        rules += user_rules
        subjects.append({"id": uid, "usernames": [uid]})
        policies.append({"id": f"{uid}-policy", "rules": [x["id"] for x in user_rules], "subjects": [uid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# -- size limits at the hub ---------------------------------------------------------------------
def size_limits() -> list[dict]:
    """The hub's `low_pass_filter` section: on every member's link (ingress), a put on a key of any
    run larger than the largest payload of that key's kind (fleet.messages.max_payload) is dropped
    at the hub, before it costs any other member a byte. Every reader refuses such a message anyway
    (fleet.messages.decode), so the limit loses nothing honest; the readers still check (an open
    hub has no limit).

    No rate limit: Zenoh 1.x has no token bucket at the hub. Its downsampling keeps a message only
    if the last one it kept on that key is 1/freq old, so of a burst all but the first are lost, and
    honest members send bursts (a restarted or thawed vessel answers the states it slept over at
    once; a loaded sender batches two steps of one key). The plant's and the recorder's budgets
    (fleet.topics.KeyBudget: one message per key per step and a burst) bound what a flood costs."""
    kinds = [(f"fleet/*/ship/*/{k}", k) for k in topics.SHIP_KINDS]
    kinds += [(f"fleet/*/{k}", k) for k in topics.RUN_KINDS] + [(f"fleet/*/{topics.LEADER_EVENTS}", "events")]
    return [{"id": f"fleet-size-{n}", "flows": ["ingress"], "messages": ["put"], "key_exprs": [key],
             "size_limit": m.max_payload(kind)} for n, (key, kind) in enumerate(kinds)]


# -- files readable by their owner only ----------------------------------------------------------
def private_dir(path: Path) -> Path:
    """Make directory `path` (not there yet) with mode 0700."""
    path = Path(path)
    path.mkdir(mode=0o700, parents=False)
    os.chmod(path, 0o700)  # whatever the umask
    return path


def write_private(path: Path, text: str) -> Path:
    """Write a new file with mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(path)


def load_credentials(path: str | os.PathLike) -> Credentials:
    """A node's credentials from its JSON file {"user": ..., "password": ...}; one clear ValueError
    for a missing, unreadable, malformed or group/world-readable file."""
    p = Path(path)
    try:
        with open_regular(p) as f:
            st = os.fstat(f.fileno())
            raw = f.read(4096)
    except OSError as exc:
        raise ValueError(f"credentials file {p}: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"credentials file {p}: must be readable by its owner only "
                         f"(mode {stat.S_IMODE(st.st_mode):o}; chmod 600 it)")
    try:
        d = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise ValueError(f"credentials file {p}: not JSON") from None
    user, password = (d.get("user"), d.get("password")) if isinstance(d, dict) else (None, None)
    if not (isinstance(user, str) and user and set(user) <= _USER_CHARS):
        raise ValueError(f"credentials file {p}: $.user must be a name of a-z, 0-9 and '-'")
    if not (isinstance(password, str) and len(password) >= 16 and ":" not in password):
        raise ValueError(f"credentials file {p}: $.password must be a string of >= 16 characters without ':'")
    return Credentials(user, password)


@dataclass(frozen=True)
class RunAuth:
    """The files of one run's authentication: the hub's dictionary and ACL, one credentials file per user."""

    directory: Path
    acl: dict
    credentials: dict[str, Path]  # user -> its credentials file

    @property
    def dictionary(self) -> Path:
        return self.directory / DICTIONARY


def generate(directory: Path, run: str, roles: Sequence[Role]) -> RunAuth:
    """Fresh random passwords for every role of `run`, written into new private directory `directory`."""
    d = private_dir(Path(directory))
    creds = {r.user: Credentials(r.user, secrets.token_urlsafe(24)) for r in roles}
    write_private(d / DICTIONARY, "".join(f"{c.user}:{c.password}\n" for c in creds.values()))
    files = {u: write_private(d / f"{u}.json", json.dumps({"user": c.user, "password": c.password}) + "\n")
             for u, c in creds.items()}
    acl = acl_config(run, roles)
    write_private(d / ACL_FILE, json.dumps(acl, indent=1) + "\n")
    return RunAuth(d, acl, files)


def load_run_auth(directory: Path) -> RunAuth:
    """What `generate` wrote, read back (for `fleet hub --auth DIR` given an existing directory)."""
    d = Path(directory)
    try:
        acl = json.loads((d / ACL_FILE).read_text())
        (d / DICTIONARY).stat()
    except (OSError, ValueError) as exc:
        raise ValueError(f"{d}: not a credentials directory ({exc})") from None
    return RunAuth(d, acl, {p.stem: p for p in sorted(d.glob("*.json")) if p.name != ACL_FILE})


def remaining(auth: RunAuth | None) -> bool:
    """Whether any of the run's secrets are still on disk (after `remove`)."""
    return auth is not None and auth.directory.exists()


def remove(auth: RunAuth | None) -> None:
    if auth is not None:
        shutil.rmtree(auth.directory, ignore_errors=True)


# -- Zenoh configuration -------------------------------------------------------------------------
def configure_hub(c: zenoh.Config, auth: RunAuth | None, tls_cert: str | None = None,
                  tls_key: str | None = None) -> None:
    """The hub's rules: with `auth`, only the run's users, each exactly its keys (acl_config), and
    no put larger than its kind allows (size_limits). Without, it is open (tests of the nodes' own
    checks, benchmarks)."""
    if auth is not None:
        c.insert_json5("low_pass_filter", json.dumps(size_limits()))
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(auth.dictionary)))
        c.insert_json5("access_control", json.dumps(auth.acl))
    if tls_cert or tls_key:
        if not (tls_cert and tls_key):
            raise ValueError("a TLS hub needs both --tls-cert and --tls-key")
        c.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(tls_cert)))
        c.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(tls_key)))


def configure_node(c: zenoh.Config, creds: Credentials | None, tls_ca: str | None = None) -> None:
    if creds is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(creds.user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(creds.password))
    if tls_ca:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_ca)))


def make_tls(directory: Path, names: Sequence[str]) -> tuple[Path, Path, Path]:
    """A private CA and a hub certificate for `names` (IP addresses or DNS names) with the openssl
    command: (ca.pem, hub.pem, hub-key.pem). Nodes get ca.pem alone (`--tls-ca`)."""
    if shutil.which("openssl") is None:
        raise ValueError("making TLS certificates needs the openssl command (or give --tls-cert/--tls-key)")
    d = Path(directory)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca, ca_key, cert, key, csr = d / "ca.pem", d / "ca-key.pem", d / "hub.pem", d / "hub-key.pem", d / "hub.csr"
    san = ",".join(("IP:" if n.replace(".", "").isdigit() or ":" in n else "DNS:") + n for n in names)
    ext = d / "hub.ext"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                   "extendedKeyUsage=serverAuth\n")
    steps = [
        ["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "30",
         "-subj", "/CN=fleetsim run CA", "-keyout", str(ca_key), "-out", str(ca)],
        ["req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", f"/CN={names[0]}",
         "-keyout", str(key), "-out", str(csr)],
        ["x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-days", "30",
         "-extfile", str(ext), "-out", str(cert)],
    ]
    old = os.umask(0o077)
    try:
        for args in steps:
            p = subprocess.run(["openssl", *args], capture_output=True, text=True)
            if p.returncode != 0:
                raise ValueError(f"openssl {args[0]} failed: {p.stderr.strip().splitlines()[-1:]}")
    finally:
        os.umask(old)
    for f in (csr, ext, d / "ca.srl"):
        f.unlink(missing_ok=True)
    return ca, cert, key


AUTH_DIR = ".auth"  # in a run's directory while its launcher runs
OWNER = "launcher.pid"  # in AUTH_DIR: the launcher that made it (for the sweep of a killed one's files)


def run_auth(rdir: Path, run: str, ship_groups: Iterable[Sequence[int]], leader: bool = False) -> RunAuth:
    """The credentials of a run that `fleet run` starts, in <rdir>/.auth (mode 0700, files 0600),
    removed by the launcher on every way out it sees, and by the next `fleet run` in the same output
    directory if a SIGKILL left them (`remove_stale`). Kept inside the run directory so that a
    launcher killed outright leaves nothing outside it; they open that run's hub only, which dies with it."""
    auth = generate(Path(rdir).resolve() / AUTH_DIR, run, run_roles(ship_groups, leader))
    write_private(auth.directory / OWNER, f"{os.getpid()}\n")
    return auth


def _launcher_alive(pid: int) -> bool:
    """Whether process `pid` is a running fleet launcher (a reused pid of some other program is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: leave its files alone
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        return b"launch.cli" in cmd or b"fleet" in cmd  # python -m launch.cli run, or the fleet script
    except OSError:
        return True  # no /proc: believe the pid


def remove_stale(out: Path) -> list[Path]:
    """Delete the credentials a killed launcher left in any run directory under `out` (its pid is
    gone); returns what was deleted. Directories of a launcher still running are left alone."""
    gone = []
    try:
        dirs = sorted(Path(out).glob(f"*/{AUTH_DIR}"))
    except OSError:
        return gone
    for d in dirs:
        if d.is_symlink() or not d.is_dir():
            continue
        try:
            pid = int((d / OWNER).read_text()[:32].strip())
        except (OSError, ValueError):
            pid = 0  # made before owners were written, or cut while written: nobody's now
        if pid and pid != os.getpid() and _launcher_alive(pid):
            continue
        shutil.rmtree(d, ignore_errors=True)
        if not d.exists():
            gone.append(d)
    return gone


def _ship_groups(texts: Sequence[str]) -> list[tuple[int, ...]]:
    try:
        groups = [tuple(int(x) for x in t.split(",") if x.strip()) for t in texts]
    except ValueError:
        raise ValueError(f"--vessels takes ship ids per process like `1 2,3`; got {' '.join(texts)!r}") from None
    if not all(groups):
        raise ValueError("--vessels: every process needs at least one ship id")
    return groups


def hub_security(a: object) -> tuple[RunAuth | None, str | None, str | None]:
    """What `fleet hub` was given or asked to make: (credentials and ACL, TLS certificate, TLS key).
    Prints what to hand to which node."""
    auth = None
    d = getattr(a, "auth", None)
    if d is not None:
        if (Path(d) / ACL_FILE).exists():
            auth = load_run_auth(Path(d))
        else:
            run, vessels = getattr(a, "run", None), getattr(a, "vessels", None)
            if not run or not vessels:
                raise ValueError(f"--auth {d}: no credentials there yet; give --run RUN and --vessels IDS to make them")
            auth = generate(Path(d), run, run_roles(_ship_groups(vessels), leader=True))
        print(f"hub: admitting only {', '.join(auth.credentials)}; each node takes its own file: "
              + " ".join(f"--credentials {p}" for p in auth.credentials.values()), flush=True)
    else:
        print("hub: no --auth: open to anyone who reaches it", flush=True)
    cert, key = getattr(a, "tls_cert", None), getattr(a, "tls_key", None)
    make = getattr(a, "make_tls", None)
    if make is not None:
        names = getattr(a, "tls_name", None)
        if not names:
            raise ValueError("--make-tls needs --tls-name HOST (an address or name the nodes connect to)")
        ca, c, k = make_tls(Path(make), names)
        cert, key = str(c), str(k)
        print(f"hub: TLS certificate for {', '.join(names)}; nodes take --tls-ca {ca}", flush=True)
    return auth, cert, key
