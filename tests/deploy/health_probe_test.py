#!/usr/bin/env python3
"""stwam-health against a real stwam-server (ctest label `integration`).

Exit codes: 2 bad usage; 3 nothing answers; 1 NOT_SERVING while the model loads (the server is held
NOT_SERVING with --debug_delay_model_load_s), 0 with --accept_not_serving (the liveness mode);
0 once SERVING, for the whole server and for stwam.v1.PolicyService; 1 for an unknown service.
"""

import os
import socket
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import deploy_lib as d  # noqa: E402


def probe(*args, timeout=30):
    rc, out, err = d.run([d.require_binary("STWAM_HEALTH_BINARY"), *args], timeout)
    print(f"stwam-health {' '.join(args)} -> {rc}: {(out + err).strip()}")
    return rc


def main():
    d.require_binary("STWAM_HEALTH_BINARY")
    d.require_binary("STWAM_SERVER_BINARY")
    work = d.temp_dir("health")

    d.check(probe("--timeout_ms=abc") == 2 and probe("--quiet=maybe") == 2, "a bad flag value must exit 2")
    d.check(probe("--no_such_flag") == 2 and probe("stray") == 2, "an unknown flag or an argument must exit 2")
    # A port nobody listens on (bound, never listening, so nothing else can take it meanwhile).
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
        d.check(probe(f"--target={dead}", "--timeout_ms=500") == 3, "no server must exit 3")
        d.check(probe(f"--target={dead}", "--timeout_ms=300", "--wait_s=1") == 3, "--wait_s must give up")

    server = d.Server("server", work, ["--debug_delay_model_load_s=6"]).wait_ports()
    t = f"--target={server.address}"
    d.check(probe(t) == 1, "NOT_SERVING while loading must exit 1")
    d.check(probe(t, "--accept_not_serving") == 0, "--accept_not_serving must accept NOT_SERVING")
    d.check(probe(t, "--wait_s=120", timeout=150) == 0, "--wait_s must wait until SERVING")
    d.check(probe(t) == 0, "SERVING must exit 0")
    d.check(probe(t, "--service=stwam.v1.PolicyService") == 0, "stwam.v1.PolicyService must be SERVING")
    d.check(probe(t, "--service=no.such.Service") in (1, 3), "an unknown service must not pass")
    d.check(probe(t, "--service", "stwam.v1.PolicyService", "--quiet") == 0, "'--flag value' form must work")
    print("PASSED: health_probe")


if __name__ == "__main__":
    main()
