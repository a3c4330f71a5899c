#!/usr/bin/env python3
"""The Python side of scripts/gpu-check.sh: the environment report, the staged dependencies and the
summary. Standard library only (it runs before anything is known about the machine); the torch
facts come from TORCH_PYTHON, the interpreter that has torch.

  gpu_check.py env --out=DIR --deps=DIR --torch_python=PY --device=cuda
      writes DIR/env.json (machine, GPU, torch, build prerequisites with what stands in for each
      missing one) and DIR/env.sh (the facts gpu-check.sh acts on); missing prerequisites go to
      stderr as well.
  gpu_check.py stage --official=DIR --deps=DIR [--parity=DIR] [--official_commit=SHA] [--stwam_bench=BIN]
      copies into DIR (the ignored .gpu-deps/) what the GPU machine lacks: the official code
      (src/, scripts/, configs/; no file over 1 MiB), the parity fixtures of ParityDevice, the
      presets' config.json (configs/, from BIN --print_config, for when the GPU build fails), and
      prefix.tar.xz (a CMake/pkg-config prefix from this Debian machine's packages: nlohmann-json,
      PCRE2, ICU, pkgconf, the googletest sources).
  gpu_check.py unpack --deps=DIR --into=DIR
      extracts prefix.tar.xz (Python's lzma: no xz binary needed).
  gpu_check.py nocair IN OUT
      writes config IN with cair.enabled = false (the variant the official code can build without
      transformers).
  gpu_check.py summary --out=DIR
      reads the step records and results under DIR, writes DIR/summary.json and prints the table.
"""

import argparse
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

MIB = 1 << 20
MAX_OFFICIAL_FILE = 1 * MIB  # Checkpoints, videos and caches stay behind.
PARITY_FILES = ["stwam_action_path.io.safetensors", "stwam_action_path.weights.safetensors",
                "dino_encoder.timm.weights.safetensors", "wan_vae_encoder.weights.safetensors"]
PRESETS = ["paper-libero", "paper-robotwin", "demo", "tiny"]
STAGES = ["vae", "dino", "vlm", "cair", "prefill", "denoise"]
# What prefix.tar.xz holds, as (path on this machine, path in the prefix).
LIBDIR = "/usr/lib/x86_64-linux-gnu"
PREFIX_FILES = [
    ("/usr/include/nlohmann", "include/nlohmann"), ("/usr/share/cmake/nlohmann_json", "share/cmake/nlohmann_json"),
    ("/usr/include/pcre2.h", "include/pcre2.h"), (f"{LIBDIR}/libpcre2-8.so.0", "lib/libpcre2-8.so.0"),
    ("/usr/include/unicode", "include/unicode"), (f"{LIBDIR}/libicuuc.so.72", "lib/libicuuc.so.72"),
    (f"{LIBDIR}/libicudata.so.72", "lib/libicudata.so.72"), ("/usr/bin/pkgconf", "bin/pkg-config"),
    (f"{LIBDIR}/libpkgconf.so.3", "lib/libpkgconf.so.3"), ("/usr/src/googletest", "src/googletest"),
]
# The linker's names, as symbolic links inside the archive (the archive itself is one plain file).
PREFIX_LINKS = {"lib/libpcre2-8.so": "libpcre2-8.so.0", "lib/libicuuc.so": "libicuuc.so.72",
                "lib/libicudata.so": "libicudata.so.72"}
PC_FILES = {
    "libpcre2-8.pc": "Name: libpcre2-8\nDescription: PCRE2 (8 bit)\nVersion: 10.42\n"
                     "Libs: -L${libdir} -lpcre2-8\nCflags: -I${includedir}\n",
    "icu-uc.pc": "Name: icu-uc\nDescription: ICU common and data\nVersion: 72.1\n"
                 "Libs: -L${libdir} -licuuc -licudata\nCflags: -I${includedir}\n",
}


def run(cmd, timeout=60):
    """(rc, stdout + stderr) of cmd; rc 127 when it cannot be started."""
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        return r.returncode, (r.stdout + r.stderr).strip()
    except (OSError, subprocess.TimeoutExpired) as e:
        return 127, f"{type(e).__name__}: {e}"


TORCH_PROBE = r"""
import json, torch
out = {"version": torch.__version__, "cuda": torch.version.cuda, "cudnn": None,
       "cuda_available": torch.cuda.is_available(), "cxx11_abi": bool(torch._C._GLIBCXX_USE_CXX11_ABI),
       "cmake_prefix_path": torch.utils.cmake_prefix_path, "devices": []}
try:
    out["cudnn"] = torch.backends.cudnn.version()
except Exception:
    pass
for i in range(torch.cuda.device_count() if out["cuda_available"] else 0):
    p = torch.cuda.get_device_properties(i)
    out["devices"].append({"name": p.name, "capability": list(torch.cuda.get_device_capability(i)),
                           "memory_bytes": p.total_memory})
try:
    import transformers
    out["transformers"] = getattr(transformers, "__version__", "?")
    out["transformers_qwen3_vl"] = hasattr(transformers, "Qwen3VLForConditionalGeneration")
except Exception:
    out["transformers"], out["transformers_qwen3_vl"] = None, False
for name in ("numpy", "einops", "safetensors", "tqdm", "PIL"):
    try:
        __import__(name)
        out[name] = True
    except Exception:
        out[name] = False
print(json.dumps(out))
"""


def torch_facts(torch_python):
    rc, text = run([torch_python, "-c", TORCH_PROBE], timeout=180)
    if rc != 0:
        return {"error": f"{torch_python} cannot import torch (rc {rc}): {text[-1500:]}"}
    return json.loads(text.splitlines()[-1])


def pkg_config_has(module):
    return shutil.which("pkg-config") is not None and run(["pkg-config", "--exists", module])[0] == 0


def cmake_package_dir(name, extra=()):
    """The directory of a system <name>Config.cmake, or None."""
    roots = [f"{LIBDIR}/cmake", "/usr/lib/cmake", "/usr/share/cmake", "/usr/local/lib/cmake", "/usr/local/share/cmake"]
    for root in list(extra) + roots:
        for d in (Path(root) / name, Path(root)):
            if (d / f"{name}Config.cmake").is_file() or (d / f"{name.lower()}-config.cmake").is_file():
                return str(d)
    return None


def prerequisites(torch, deps):
    """Each build prerequisite of the model-only build and ParityDevice: found or not, and what the
    staged .gpu-deps provides instead."""
    staged = (Path(deps) / "prefix.tar.xz").is_file()
    fallback = "staged (.gpu-deps/prefix.tar.xz)" if staged else None
    abi = torch.get("cxx11_abi", True)
    gtest_dir = cmake_package_dir("GTest")
    nvcc = shutil.which("nvcc") or ("/usr/local/cuda/bin/nvcc" if os.access("/usr/local/cuda/bin/nvcc", os.X_OK)
                                    else None)
    items = {
        "cmake": (shutil.which("cmake") is not None, None),
        "c++": (shutil.which("c++") is not None or shutil.which("g++") is not None, None),
        "ninja": (shutil.which("ninja") is not None, "Unix Makefiles"),
        "pkg-config": (shutil.which("pkg-config") is not None, fallback),
        "nlohmann_json": (cmake_package_dir("nlohmann_json") is not None, fallback),
        "libpcre2-8": (pkg_config_has("libpcre2-8"), fallback),
        "icu-uc": (pkg_config_has("icu-uc"), fallback),
        # The system libgtest is built with the new C++ ABI; a torch built with the old one needs a
        # googletest compiled with its flags (from /usr/src/googletest or the staged sources).
        "googletest": (gtest_dir is not None and abi, "built from source with the torch ABI"
                       if Path("/usr/src/googletest").is_dir() or staged else None),
        "torch": ("error" not in torch, None),
        "nvcc (find_package(Torch) with CUDA)": (nvcc is not None or not torch.get("cuda"), None),
    }
    return {name: {"found": bool(ok), "instead": None if ok else alt} for name, (ok, alt) in items.items()}, nvcc


def nvidia_smi():
    if shutil.which("nvidia-smi") is None:
        return {"error": "nvidia-smi not found"}
    rc, query = run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm,power.limit",
                     "--format=csv,noheader"])
    _, full = run(["nvidia-smi"])
    return {"query": query if rc == 0 else None, "text": full}


def cmd_env(a):
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch = torch_facts(a.torch_python)
    prereq, nvcc = prerequisites(torch, a.deps)
    env = {"time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": platform.node(),
           "cpus": os.cpu_count(), "platform": platform.platform(), "device": a.device,
           "torch_python": a.torch_python, "torch": torch, "nvidia_smi": nvidia_smi(), "nvcc": nvcc,
           "cmake": run(["cmake", "--version"])[1].splitlines()[0] if shutil.which("cmake") else None,
           "compiler": run(["c++", "--version"])[1].splitlines()[0] if shutil.which("c++") else None,
           "prerequisites": prereq}
    os_release = Path("/etc/os-release")
    if os_release.is_file():
        env["os"] = dict(line.split("=", 1) for line in os_release.read_text().splitlines() if "=" in line)
    (out / "env.json").write_text(json.dumps(env, indent=2) + "\n")
    missing = [f"{k} (instead: {v['instead'] or 'nothing'})" for k, v in prereq.items() if not v["found"]]
    for m in missing:
        print(f"[gpu-check] missing prerequisite: {m}", file=sys.stderr)
    if "error" in torch:
        print(f"[gpu-check] {torch['error']}", file=sys.stderr)
    facts = {"TORCH_OK": int("error" not in torch), "TORCH_PREFIX": torch.get("cmake_prefix_path") or "",
             "TORCH_CXX11_ABI": int(torch.get("cxx11_abi", True)), "HAVE_NINJA": int(prereq["ninja"]["found"]),
             "NEED_PREFIX": int(any(not prereq[k]["found"] for k in ("pkg-config", "nlohmann_json", "libpcre2-8",
                                                                      "icu-uc"))),
             "HAVE_PKG_CONFIG": int(prereq["pkg-config"]["found"]), "NVCC": nvcc or "",
             "SYSTEM_GTEST": int(prereq["googletest"]["found"]),
             "OFFICIAL_CAIR": int(bool(torch.get("transformers_qwen3_vl"))),
             "CUDA_ARCH": ".".join(map(str, torch["devices"][0]["capability"])) if torch.get("devices") else ""}
    (out / "env.sh").write_text("".join(f"{k}='{v}'\n" for k, v in facts.items()))
    return 0


def _copy_tree(src, dst, max_file):
    """Copies src to dst without files over max_file bytes, caches or VCS folders; returns the
    skipped files."""
    skipped = []
    for root, dirs, files in os.walk(src):
        dirs[:] = [d for d in dirs if d not in (".git", "__pycache__", ".ipynb_checkpoints")]
        for f in files:
            p = Path(root) / f
            rel = p.relative_to(src)
            if p.stat().st_size > max_file or p.suffix in (".pyc",):
                skipped.append(str(rel))
                continue
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dst / rel)
    return skipped


def _official_commit(official, given):
    if given:
        return given
    rc, text = run(["git", "-C", str(official), "rev-parse", "HEAD"])
    return text if rc == 0 else None


def stage_prefix(deps):
    """prefix.tar.xz from this machine's Debian packages; returns its members' sources."""
    with tarfile.open(deps / "prefix.tar.xz", "w:xz") as tar:
        for src, name in PREFIX_FILES:
            if not os.path.exists(src):
                raise FileNotFoundError(f"{src} (install the Debian package that has it)")
            tar.add(os.path.realpath(src), arcname=name)
        for name, target in PREFIX_LINKS.items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname, info.mtime = tarfile.SYMTYPE, target, int(time.time())
            tar.addfile(info)
        for name, body in PC_FILES.items():
            data = ("prefix=${pcfiledir}/../..\nlibdir=${prefix}/lib\nincludedir=${prefix}/include\n" + body).encode()
            info = tarfile.TarInfo(f"lib/pkgconfig/{name}")
            info.size, info.mtime = len(data), int(time.time())
            tar.addfile(info, io.BytesIO(data))
    return [src for src, _ in PREFIX_FILES]


def stage_configs(deps, stwam_bench):
    """configs/<preset>.json from `stwam-bench --print_config`: what the official side needs when the
    GPU machine's build fails. Returns the presets written."""
    if not stwam_bench or not os.access(stwam_bench, os.X_OK):
        print("[gpu-check] no stwam-bench built here: no configs/ staged (the GPU build must succeed)",
              file=sys.stderr)
        return []
    (deps / "configs").mkdir()
    written = []
    for preset in PRESETS:
        rc, text = run([stwam_bench, f"--preset={preset}", "--print_config"])
        if rc == 0:
            (deps / "configs" / f"{preset}.json").write_text(text + "\n")
            written.append(preset)
    return written


def cmd_stage(a):
    deps, official = Path(a.deps), Path(a.official)
    if not (official / "src" / "fastwam").is_dir():
        sys.exit(f"--official={official}: no src/fastwam (a checkout of the official ST-WAM repository)")
    if deps.exists():
        shutil.rmtree(deps)
    (deps / "official").mkdir(parents=True)
    skipped = []
    for part in ("src", "scripts", "configs"):
        if (official / part).is_dir():
            skipped += [f"{part}/{s}" for s in _copy_tree(official / part, deps / "official" / part, MAX_OFFICIAL_FILE)]
    for f in ("LICENSE", "README.md", "pyproject.toml"):
        if (official / f).is_file():
            shutil.copy2(official / f, deps / "official" / f)
    commit = _official_commit(official, a.official_commit)
    (deps / "official" / "COMMIT").write_text((commit or "unknown") + "\n")
    (deps / "parity").mkdir()
    for f in PARITY_FILES:
        shutil.copy2(Path(a.parity) / f, deps / "parity" / f)
    configs = stage_configs(deps, a.stwam_bench)
    sources = stage_prefix(deps)
    size = sum(p.stat().st_size for p in deps.rglob("*") if p.is_file())
    manifest = {"official_commit": commit, "configs": configs, "official_skipped_over_1MiB": skipped, "parity_files": PARITY_FILES,
                "prefix_sources": sources, "bytes": size}
    (deps / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"[gpu-check] staged {deps}: {size / MIB:.1f} MiB (official {commit}, {len(skipped)} large files left out)")
    return 0 if size < 40 * MIB else 1


def cmd_unpack(a):
    into = Path(a.into)
    into.mkdir(parents=True, exist_ok=True)
    with tarfile.open(Path(a.deps) / "prefix.tar.xz", "r:xz") as tar:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.12 (and security updates of older ones).
            tar.extractall(into, filter="data")
        else:
            tar.extractall(into)
    return 0


def cmd_nocair(a):
    config = json.loads(Path(a.input).read_text())
    config.setdefault("cair", {})["enabled"] = False
    Path(a.output).write_text(json.dumps(config, indent=2) + "\n")
    return 0


def _load(path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _bench_row(b):
    """The table's numbers of one stwam-bench / official result (None when absent or failed)."""
    if not b or "stages_ms" not in b:
        return None if not b else {"error": b.get("error", "no stages_ms")}
    st = b["stages_ms"]
    return {"total_ms": st["total"]["median"], "chunks_per_second": b.get("chunks_per_second"),
            "stages_ms": {k: st[k]["median"] for k in STAGES if k in st and st[k]}}


def parity_results(path):
    """ParityDevice.* from the gtest JSON: each test's outcome and its recorded properties."""
    doc = _load(path)
    if doc is None:
        return {"error": f"{path} missing or unreadable (the test binary did not run)"}
    tests = []
    for suite in doc.get("testsuites", []):
        for t in suite.get("testsuite", []):
            entry = {"name": f"{suite['name']}.{t['name']}", "passed": not t.get("failures"),
                     "skipped": t.get("result") == "SKIPPED" or t.get("status") == "NOTRUN"}
            entry.update({k: v for k, v in t.items() if k.startswith("bf16_")})
            if t.get("failures"):
                entry["failures"] = [f.get("failure", "")[:1000] for f in t["failures"]]
            tests.append(entry)
    return {"tests": tests, "passed": sum(t["passed"] and not t["skipped"] for t in tests),
            "failed": sum(not t["passed"] for t in tests), "skipped": sum(t["skipped"] for t in tests)}


def _by_batch(doc):
    """stwam-bench --json output (one report, or an array for a --batch list) by batch size."""
    reports = doc if isinstance(doc, list) else [doc] if isinstance(doc, dict) else []
    return {r.get("batch"): r for r in reports}


def result_rows(out, run_info, official):
    cxx, cxx_nocair = _by_batch(_load(out / "cxx.json")), _by_batch(_load(out / "cxx_nocair.json"))
    rows = []
    for batch in run_info["batches"]:
        row = {"batch": batch, "cxx": _bench_row(cxx.get(batch)), "cxx_nocair": _bench_row(cxx_nocair.get(batch))}
        o = (official or {}).get("results", {}).get(str(batch), {}).get("official")
        row["official"] = _bench_row(o)
        if o and row["official"] is not None:
            row["official"].update({"mode": o.get("mode"), "cair": o.get("cair")})
        # The ratio compares like with like: without CAIR on the official side, the C++ run without it.
        basis = "cxx_nocair" if row["cxx_nocair"] and not (row["official"] or {}).get("cair") else "cxx"
        c, f = row[basis], row["official"]
        if c and f and "total_ms" in c and "total_ms" in f and c["total_ms"] > 0:
            row["ratio_official_over_cxx"] = f["total_ms"] / c["total_ms"]
            row["ratio_basis"] = basis
        rows.append(row)
    return rows


def print_table(summary):
    r = summary["run"]
    print(f"\n=== gpu-check: preset {r['preset']}, {r['device']}, {r['dtype']}; median ms per action chunk ===")
    print(f"{'batch':>5} {'C++':>10} {'C++ noCAIR':>11} {'official':>10} {'off/C++':>8}  stages of the C++ run "
          f"in the ratio ({', '.join(STAGES)})")
    for row in summary["rows"]:
        def cell(x, width):
            if not x:
                return f"{'-':>{width}}"
            return f"{'FAILED':>{width}}" if "error" in x else f"{x['total_ms']:>{width}.1f}"
        ratio = row.get("ratio_official_over_cxx")
        stages = (row["cxx_nocair"] or row["cxx"] or {}).get("stages_ms", {})
        print(f"{row['batch']:>5} {cell(row['cxx'], 10)} {cell(row['cxx_nocair'], 11)} {cell(row['official'], 10)} "
              f"{(f'{ratio:.2f}x' if ratio else '-'):>8}  " + " ".join(f"{stages.get(k, 0):.1f}" for k in STAGES))
    p = summary["parity"]
    if "error" in p:
        print(f"ParityDevice: {p['error']}")
    else:
        print(f"ParityDevice: {p['passed']} passed, {p['failed']} failed, {p['skipped']} skipped" +
              "".join(f"; bf16 relative error {t['bf16_relative_to_scale']}" for t in p["tests"]
                      if "bf16_relative_to_scale" in t))
    failed = [k for k, v in summary["steps"].items() if v["rc"] != 0]
    print("steps failed: " + (", ".join(f"{k} (rc {summary['steps'][k]['rc']})" for k in failed) if failed
                              else "none"))
    for n in summary["notes"]:
        print(f"note: {n}")


def cmd_summary(a):
    out = Path(a.out)
    run_info = _load(out / "run.json") or {"batches": [], "preset": "?", "device": "?", "dtype": "?"}
    steps = {}
    if (out / "steps.jsonl").is_file():
        for line in (out / "steps.jsonl").read_text().splitlines():
            if line.strip():
                s = json.loads(line)
                steps[s.pop("step")] = s
    official = _load(out / "official" / "summary.json")
    notes = ["the official infer_action takes batch 1 only: batch 1 is infer_action itself, batch N > 1 is "
             "scripts/bench-official.py batched_infer_action (the official methods with N queries at once; "
             "its mode is 'batched' in official/summary.json)"]
    if official and official.get("build", {}).get("cair_error"):
        notes.append("official model built without CAIR: " + official["build"]["cair_error"])
    config = _load(out / "config.json") or {}
    if official and config.get("cair", {}).get("enabled") and not (official.get("sizes") or {}).get("cair"):
        notes.append("the preset has CAIR, the official model was built without it (no transformers with Qwen3-VL "
                     "here): official / C++ compares against the C++ run without CAIR (cxx_nocair.json)")
    if official is None:
        notes.append("no official results (see the official step's log)")
    env = _load(out / "env.json") or {}
    summary = {"run": run_info, "steps": steps, "parity": parity_results(out / "parity_device.json"),
               "rows": result_rows(out, run_info, official), "notes": notes,
               "env": {"torch": env.get("torch"), "gpu": (env.get("nvidia_smi") or {}).get("query"),
                       "missing_prerequisites": [k for k, v in env.get("prerequisites", {}).items()
                                                 if not v["found"]]}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_table(summary)
    print(f"written: {out / 'summary.json'}")
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("env")
    e.add_argument("--out", required=True)
    e.add_argument("--deps", default=".gpu-deps")
    e.add_argument("--torch_python", default="python3")
    e.add_argument("--device", default="cuda")
    s = sub.add_parser("stage")
    s.add_argument("--official", required=True)
    s.add_argument("--deps", default=".gpu-deps")
    s.add_argument("--parity", default=os.environ.get("STWAM_PARITY_DIR", "../shared/fixtures/parity"))
    s.add_argument("--official_commit", default=None)
    s.add_argument("--stwam_bench", default=None, help="a built stwam-bench, for configs/<preset>.json")
    u = sub.add_parser("unpack")
    u.add_argument("--deps", default=".gpu-deps")
    u.add_argument("--into", required=True)
    n = sub.add_parser("nocair")
    n.add_argument("input")
    n.add_argument("output")
    m = sub.add_parser("summary")
    m.add_argument("--out", required=True)
    a = p.parse_args(argv)
    return {"env": cmd_env, "stage": cmd_stage, "unpack": cmd_unpack, "nocair": cmd_nocair,
            "summary": cmd_summary}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
