"""``eyesync query``: the current Estimate (and status) of a running service, as a table or JSON."""

from __future__ import annotations

import json
import sys
import threading

import zenoh

from eyesync.factors.errors import EyesyncError
from eyesync.service.zenoh_io import ZenohOptions, check_id, key, open_session


def fetch(robot: str, prefix: str, options: ZenohOptions, what: str = "estimate", timeout: float = 3.0,
          session=None, warn=None) -> dict:
    """One ``get`` on ``<prefix>/<robot>/<what>``; raises EyesyncError when nothing (or an error) answers.

    Every answer is collected (no consolidation: Zenoh would keep one of two services' answers on one
    key); when they come from more than one service run, ``warn`` (a callable taking a line; default
    none) says which, and the first answer is returned.
    """
    check_id("robot id", robot)
    own = session is None
    session = session or open_session(options)
    try:
        answers, errors = [], []
        for reply in session.get(key(prefix, robot, what), timeout=timeout,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                answers.append(json.loads(reply.ok.payload.to_bytes()))
            else:
                errors.append(_error_text(reply.err.payload.to_bytes()))
    finally:
        if own:
            session.close()
    if not answers and errors:
        raise EyesyncError(f"{what}: {errors[0]}")
    if not answers:
        raise EyesyncError(f"no eyesync service answered on {key(prefix, robot, what)} within {timeout:g} s")
    runs = list(dict.fromkeys(r for r in map(_run_id, answers) if r is not None))
    if len(runs) > 1 and warn is not None:
        warn(f"warning: {len(runs)} eyesync services answered for robot {robot} (runs {', '.join(runs)}): "
             f"showing run {runs[0]}; two services of one robot publish on one key (stop one)")
    return answers[0]


def _run_id(body) -> str | None:
    """The run id of the service that answered: ``stats.service`` of an Estimate, ``service`` of a status."""
    if not isinstance(body, dict):
        return None
    service = body.get("service") or (body.get("stats") or {}).get("service") or {}
    return service.get("run_id") if isinstance(service, dict) else None


def _error_text(payload: bytes) -> str:
    """The reason in an error reply: the service sends ``{"error": "..."}``; anything else as text."""
    try:
        body = json.loads(payload)
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        return body["error"]
    return payload.decode(errors="replace")


def _fmt(v, scale=1.0, digits=4):
    return "null" if v is None else f"{v * scale:.{digits}f}"


def format_estimate(est: dict) -> str:
    """A short human-readable table of an Estimate."""
    lines = [f"estimate at robot time {est.get('stamp', 0.0):.3f} s"]
    X = est.get("T_flange_camera")
    if X is None:
        lines.append("  T_flange_camera   null  (" + est["stats"]["undetermined"].get("T_flange_camera", "") + ")")
    else:
        s = est["hand_eye_sigma"]
        t = [X[i][3] * 1e3 for i in range(3)]
        lines.append(f"  T_flange_camera   t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] mm  "
                     f"(1-sigma {', '.join(f'{v * 1e3:.3f}' for v in s['trans'])} mm; "
                     f"rot {', '.join(f'{v * 1e3:.3f}' for v in s['rot'])} mrad)")
    for name, unit, k in (("time_offset", "ms", 1e3), ("scale_error", "", 1.0), ("rotation_error", "mrad", 1e3)):
        v = est.get(name) or {}
        lines.append(f"  {name:<17} {_fmt(v.get('value'), k)} {unit} +- {_fmt(v.get('sigma'), k)}")
    jo = est.get("joint_offsets") or {}
    vals = ", ".join(_fmt(v, 1e3, 3) for v in jo.get("value", []))
    lines.append(f"  joint_offsets     [{vals}] mrad")
    st = est.get("stats", {})
    lines.append(f"  data              {st.get('joint_states', 0)} joint states, {st.get('target_detections', 0)} board, "
                 f"{st.get('line_detections', 0)} line; rejected {st.get('rejected', {}).get('total', 0)}")
    for k, why in st.get("undetermined", {}).items():
        lines.append(f"  not determined    {k}: {why}")
    sv = st.get("service")
    if isinstance(sv, dict):  # which service made it (docs/deployment.md)
        lines.append(f"  service           robot {sv.get('robot')}, run {sv.get('run_id')}, "
                     f"setup sha256 {sv.get('setup_sha256')}, host {sv.get('host')} pid {sv.get('pid')}")
    return "\n".join(lines)


def run_query(robot: str, prefix: str, options: ZenohOptions, watch: bool, as_json: bool, status: bool,
              period: float = 1.0, out=None, warn=None, stop: threading.Event | None = None) -> None:
    """Print the estimate (and status) once, or with ``watch`` every ``period`` s until ``stop`` is set
    (the CLI sets it on Ctrl-C) or interrupted.

    Once, no answer is an EyesyncError; watching, it is a line (``{"error": ...}`` with ``as_json``) and
    the watch goes on, so it can be started before the service or its first estimate. A stop ends the
    watch between two queries: a KeyboardInterrupt inside a query left Zenoh's session close waiting for
    it (the query never exited, in 2 of 2 test-suite runs on a loaded machine).
    """
    stop = stop or threading.Event()
    check_id("robot id", robot)
    warn = warn or (lambda line: print(line, file=sys.stderr, flush=True))
    # Each answer a line at once, also into a pipe (``--watch | jq``): block-buffered, a watch's first lines
    # came ~80 answers late.
    out = out or (lambda line: print(line, flush=True))
    session = open_session(options)
    try:
        while not stop.is_set():
            try:
                est = fetch(robot, prefix, options, session=session, warn=warn)
            except EyesyncError as err:
                if not watch:
                    raise
                out(json.dumps({"error": str(err)}) if as_json else f"({err})")
                stop.wait(period)
                continue
            if as_json:
                body = {"estimate": est}
                if status:
                    body["status"] = fetch(robot, prefix, options, "status", session=session, warn=warn)
                out(json.dumps(body))
            else:
                out(format_estimate(est))
                if status:
                    out(json.dumps(fetch(robot, prefix, options, "status", session=session, warn=warn), indent=1))
            if not watch:
                return
            stop.wait(period)
    finally:
        session.close()
