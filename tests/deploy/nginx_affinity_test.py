#!/usr/bin/env python3
"""Session-affine routing through nginx in front of two stwam-server replicas (label `integration`).

deploy/nginx/stwam-proxy.conf.template (grpc_pass, `hash $http_x_stwam_session consistent`) is
rendered with the two replicas' ephemeral ports and a unix-socket listener. stwam-loadgen runs 20
sessions through the proxy; each session sends its own random key as `x-stwam-session` on
CreateSession and every later call. A session exists only on the replica that created it (any other
answers NOT_FOUND), so:
  - all 20 sessions and all their calls must succeed;
  - nginx's access log must show every key on exactly one replica, and both replicas in use;
  - each replica's own counters (CreateSession OK) must match the keys the log puts on it, and no
    replica may have answered NOT_FOUND.
Then stwam-sim itself (the stwam_client library's own key) runs episodes through the
proxy, over unary calls and over a stream: no replica may answer NOT_FOUND and the simulator must
re-create no session.
Controls: the same load, and the same simulator run, WITHOUT the header (nginx then balances
round-robin) must produce NOT_FOUND, which shows the checks above can fail.
"""

import collections
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import config_check  # noqa: E402
import deploy_lib as d  # noqa: E402

SESSIONS = 20


def main():
    nginx = d.require_tool("nginx", "nginx")
    d.require_binary("STWAM_SERVER_BINARY")
    d.require_binary("STWAM_LOADGEN_BINARY")
    d.require_binary("STWAM_HEALTH_BINARY")
    work = d.temp_dir("nginx")

    servers = [d.Server(f"replica{i}", work) for i in range(2)]
    for s in servers:
        s.wait_ports()
    upstreams = [s.address for s in servers]
    by_addr = {s.address: s for s in servers}
    d.log(f"replicas: {upstreams}")

    sock = os.path.join(work, "proxy.sock")
    conf = os.path.join(work, "nginx.conf")
    with open(conf, "w") as f:
        f.write(config_check.render_nginx(f"unix:{sock}", upstreams))
    nginx_log = os.path.join(work, "nginx.out")
    proxy = d.start([nginx, "-p", work, "-c", conf, "-g", "daemon off;"], nginx_log)

    def listening():
        if proxy.poll() is not None:
            d.fail(f"nginx exited with {proxy.returncode}:\n{d.read(nginx_log)}\n{d.read(os.path.join(work, 'error.log'))}")
        return os.path.exists(sock)

    d.wait_for("nginx to listen", listening, 30)
    for s in servers:
        s.wait_serving()
    target = f"unix:{sock}"

    # The proxy's view (nginx access log): key -> replicas, and per-key calls.
    access = os.path.join(work, "access.log")
    pattern = re.compile(r"key=(\S*) uri=(\S+) upstream=(\S+) status=(\d+) grpc_status=(\S*)")

    def parse():
        routes, rpcs, lines = collections.defaultdict(set), collections.defaultdict(collections.Counter), 0
        for line in d.read(access, limit=10**9).splitlines():
            m = pattern.search(line)
            if not m:
                continue
            key, uri, upstream, status, grpc_status = m.groups()
            lines += 1
            if key and key != "-":
                routes[key].add(upstream)
                rpcs[key][uri.rsplit("/", 1)[-1]] += 1
                d.check(status == "200" and grpc_status == "0", f"key {key}: {uri} -> {status}/{grpc_status}")
        return routes, rpcs, lines

    # 20 sessions, several seconds each: CreateSession, PushFrames and Act at the control rate, CloseSession.
    # Keys are random, so all 20 may (rarely) hash to one replica; then run another 20, at most 3 rounds.
    for rounds in range(1, 4):
        rc, lg = d.loadgen(target, [f"--sessions={SESSIONS}", "--duration_s=5", "--warmup_s=0"], 120)
        d.log(f"affine round {rounds}: {lg['sessions_created']} sessions, {lg['chunks']} chunks, {lg['errors']} errors "
              f"{lg['error_kinds'] or ''}")
        d.check(rc == 0 and lg["errors"] == 0 and lg["sessions_failed"] == 0,
                f"calls failed through the proxy (rc {rc}): {lg['error_kinds']}")
        d.check(lg["sessions_created"] == SESSIONS, f"{lg['sessions_created']} of {SESSIONS} sessions created")
        d.check(lg["chunks"] >= SESSIONS, f"only {lg['chunks']} chunks for {SESSIONS} sessions")
        routes, rpcs, lines = parse()
        per_replica = collections.Counter(next(iter(v)) for v in routes.values())
        if len(per_replica) == len(upstreams):
            break

    d.check(len(routes) == SESSIONS * rounds,
            f"{len(routes)} distinct x-stwam-session keys in the access log, expected {SESSIONS * rounds}")
    split = {k: v for k, v in routes.items() if len(v) != 1}
    d.check(not split, f"keys routed to more than one replica: {split}")
    d.log(f"access log: {lines} calls; sessions per replica: {dict(per_replica)}")
    d.check(set(per_replica) == set(upstreams), f"not both replicas used: {dict(per_replica)}")
    for key, c in rpcs.items():
        d.check(c["CreateSession"] == 1 and c["CloseSession"] == 1 and c["Act"] >= 1,
                f"key {key}: unexpected calls {dict(c)}")

    # The replicas' view agrees with the proxy's.
    for addr, s in by_addr.items():
        m = s.metrics()
        created = d.metric(m, "stwam_requests_total", rpc="CreateSession", code="OK")
        not_found = d.metric(m, "stwam_requests_total", code="NOT_FOUND")
        acts = d.metric(m, "stwam_requests_total", rpc="Act", code="OK")
        d.log(f"{s.name} ({addr}): CreateSession OK {created:.0f}, Act OK {acts:.0f}, NOT_FOUND {not_found:.0f}, "
              f"sessions_active {d.metric(m, 'stwam_sessions_active'):.0f}")
        d.check(created == per_replica[addr], f"{s.name}: {created} sessions created, the proxy routed {per_replica[addr]}")
        d.check(not_found == 0, f"{s.name} answered NOT_FOUND {not_found} times")
        d.check(d.metric(m, "stwam_sessions_active") == 0, f"{s.name}: sessions left open")

    # stwam-sim through the proxy: a session across episodes (ResetSession between them), then a stream.
    sim = os.environ.get("STWAM_SIM_BINARY", "")
    if sim and os.path.exists(sim):
        def not_found_total():
            return sum(d.metric(s.metrics(), "stwam_requests_total", code="NOT_FOUND") for s in servers)

        def run_sim(tag, extra):
            summary = os.path.join(work, f"sim-{tag}.json")
            rc, out, err = d.run([sim, f"--server={target}", "--task=pick_place", "--episodes=2", "--max_steps=12",
                                  "--replan_steps=5", "--act_seed=1", "--connect_timeout_s=60",
                                  f"--summary_json={summary}", *extra], 180)
            j = {}
            if rc == 0 and os.path.exists(summary):
                with open(summary) as f:
                    j = json.load(f)
            return rc, j, out + err

        for transport in ("unary", "stream"):
            before = not_found_total()
            rc, j, out = run_sim(transport, [f"--transport={transport}"])
            d.check(rc == 0, f"stwam-sim --transport={transport} through the proxy failed (rc {rc}):\n{out[-3000:]}")
            t = j["totals"]
            nf = not_found_total() - before
            d.log(f"stwam-sim ({transport}) through nginx: {t['episodes']} episodes, {t['queries']} queries, "
                  f"{t['frames_pushed']} frames pushed, {t['sessions_reopened']} sessions re-created, {nf:.0f} NOT_FOUND")
            d.check(t["episodes"] == 2 and t["queries"] == 6, f"stwam-sim ({transport}): unexpected totals {t}")
            d.check(t["sessions_reopened"] == 0, f"stwam-sim ({transport}) re-created its session")
            d.check(nf == 0, f"stwam-sim ({transport}): the replicas answered NOT_FOUND {nf:.0f} times")

        before = not_found_total()
        rc, j, out = run_sim("control", ["--affinity_header="])
        nf = not_found_total() - before
        reopened = j.get("totals", {}).get("sessions_reopened", 0)
        d.log(f"stwam-sim control without the header: rc {rc}, {reopened} sessions re-created, {nf:.0f} NOT_FOUND")
        d.check(nf > 0 and (rc != 0 or reopened > 0),
                f"without x-stwam-session stwam-sim's session should break (rc {rc}, NOT_FOUND {nf})")
    else:
        d.log("no STWAM_SIM_BINARY (a build without MuJoCo): the stwam-sim runs through the proxy are skipped")

    # Control: no affinity header -> round-robin -> per-session calls reach the wrong replica.
    rc, lg = d.loadgen(target, ["--sessions=4", "--duration_s=2", "--warmup_s=0", "--affinity_header="], 120)
    not_found = sum(v for k, v in lg["error_kinds"].items() if "NOT_FOUND" in k)
    d.log(f"control without the header: {lg['sessions_failed']} of 4 sessions failed, {not_found} NOT_FOUND")
    d.check(rc != 0 and not_found > 0, f"without x-stwam-session the sessions should break, got {lg}")
    print("PASSED: nginx_affinity")


if __name__ == "__main__":
    main()
