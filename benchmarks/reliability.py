"""The full reliability run: the fuzz, fault, load, security and robustness tests at full counts,
then the figures section of RELIABILITY.md and reports/reliability.png.

    ./dev bench reliability                 # the full run (25-40 minutes on 2 cores), then the write-up
    ./dev bench reliability --render-only   # re-render from reports/reliability.json
    ./dev bench reliability --reduced       # the CI counts (a few minutes), to check this script

The tests are the suite's own (the default suite runs them at reduced counts);
this sets ASSETBRIDGE_RELIABILITY=full and HYPOTHESIS_PROFILE=thorough, collects what
each test measured (the `figures` fixture) and the pass/fail of every test case.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from solver import write_section

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "reports"
FIGURES = REPORTS / "reliability.json"
PLOT = REPORTS / "reliability.png"
COMMAND = "./dev bench reliability"

# (file, what it tries): the order of the table in RELIABILITY.md
SUITES = [
    (
        "tests/server/test_fuzz_api.py",
        "schemathesis over every route, scoped agent and admin keys, SQLite and PostgreSQL",
    ),
    ("tests/schemas/test_library_file_fuzz.py", "library files: truncated, flipped, lying headers, duplicates"),
    ("tests/schemas/test_wire.py", "tensor decoder (hypothesis) and the wire schemas"),
    ("tests/server/test_api_sharing.py", "export/import round trips; mutated exports through the live import route"),
    ("tests/server/test_faults.py", "SIGKILL under submissions; PostgreSQL stopped under load"),
    ("tests/client/test_flapping_server.py", "agents on a server SIGKILLed and restarted every few seconds"),
    ("tests/client/test_libraries.py", "offline bridging and the spool across one restart"),
    ("tests/client/test_python_versions.py", "the torch-free client and CLI on Python 3.9 to 3.13, live server"),
    ("tests/server/test_load.py", "32 agents, 60 s, two server processes over one PostgreSQL"),
    ("tests/server/test_concurrency.py", "concurrent writers, one and two server processes"),
    (
        "tests/server/test_auth.py",
        "the auth matrix: every route x five roles; scoped keys on every route and library field",
    ),
    ("tests/server/test_poisoning.py", "rate limits, admission checks, a key's contributions, a flooding key"),
    ("tests/server/test_snapshots.py", "restores bit for bit, atomic under concurrent writers"),
    ("tests/server/test_security.py", "names, logs, constant-time keys, pickle, body limits"),
    (
        "tests/server/test_compatibility.py",
        "the previous release's client and CLI on this server; this client, CLI and console on a newer one",
    ),
    ("tests/server/test_upgrades.py", "a rolling upgrade from the previous release; every migration down and up"),
    ("tests/server/test_retention.py", "events and bridge counts past their retention, in batches"),
    ("tests/server/test_growth.py", "a simulated year: every table bounded, the console's totals right"),
    ("tests/server/test_backup.py", "pg_dump of a serving deployment, restored into a working copy"),
    ("tests/core/test_numerical_robustness.py", "identical assets, u = 0, lambda = 0, 1e-8 / 1e8 scaling"),
    ("tests/core/test_bridge.py", "the solver against quadprog and enumeration (hypothesis)"),
]


def run_tests(junit: Path, full: bool) -> float:
    env = {
        **os.environ,
        "ASSETBRIDGE_RELIABILITY": "full" if full else "reduced",
        "HYPOTHESIS_PROFILE": "thorough" if full else "default",
        "ASSETBRIDGE_FIGURES_OUT": str(FIGURES),
        "CI": "true",  # a missing PostgreSQL fails the run instead of skipping half of it
    }
    files = [f for f, _ in SUITES]
    # one process (-n 0): the figures the tests record are gathered in the process that writes them out
    command = [sys.executable, "-m", "pytest", *files, "-p", "no:cacheprovider", f"--junitxml={junit}", "-q", "-n", "0"]
    print("running:", " ".join(command[2:]), flush=True)
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, env=env, check=False)
    return time.perf_counter() - start


def read_junit(junit: Path) -> dict[str, dict]:
    """Per test file: cases, failures, skipped, seconds."""
    per_file: dict[str, dict] = {f: {"cases": 0, "failed": 0, "skipped": 0, "seconds": 0.0} for f, _ in SUITES}
    for case in ET.parse(junit).getroot().iter("testcase"):
        module = case.get("classname", "").split(".")
        name = "/".join(module) + ".py"
        row = per_file.setdefault(name, {"cases": 0, "failed": 0, "skipped": 0, "seconds": 0.0})
        row["cases"] += 1
        row["seconds"] += float(case.get("time", 0))
        row["failed"] += any(child.tag in ("failure", "error") for child in case)
        row["skipped"] += any(child.tag == "skipped" for child in case)
    return per_file


def held(row: dict) -> str:
    if row["cases"] == 0:
        return "not run"
    if row["failed"]:
        return f"**{row['failed']} FAILED**"
    return "all held" + (f" ({row['skipped']} skipped)" if row["skipped"] else "")


def render(data: dict) -> str:
    meta, fig, per_file = data["meta"], data["figures"], data["tests"]
    lines = [
        "## Figures of the last full run" if meta["full"] else "## Figures of a reduced run (not the full counts)",
        "",
        f"`{COMMAND}{'' if meta['full'] else ' --reduced'}` "
        f"({'full counts' if meta['full'] else 'REDUCED counts, as in CI'}) on {meta['finished']} ({meta['machine']}), "
        f"commit {meta.get('commit', 'not recorded')}: "
        f"{sum(r['cases'] for r in per_file.values())} test cases in {data['wall_s'] / 60:.1f} min, "
        f"{sum(r['failed'] for r in per_file.values())} failed.",
        "",
        "| suite | what it tries | cases | seconds | result |",
        "|---|---|---:|---:|---|",
    ]
    for file, what in SUITES:
        row = per_file.get(file, {"cases": 0, "failed": 0, "skipped": 0, "seconds": 0.0})
        lines.append(f"| `{file}` | {what} | {row['cases']} | {row['seconds']:.0f} | {held(row)} |")
    lines += ["", *fuzz_lines(fig), *fault_lines(fig), *flap_lines(fig), *load_lines(fig), *growth_lines(fig)]
    lines += ["", f"![load and memory over the run]({PLOT.relative_to(ROOT)})", ""]
    return "\n".join(lines) + "\n"


def fuzz_lines(fig: dict) -> list[str]:
    out = ["### API fuzzing", ""]
    for kind in ("sqlite", "postgresql"):
        f = fig.get(f"fuzz_api_{kind}")
        if f:
            warnings = "; ".join(f.get("warnings", [])) or "none"
            out.append(
                f"- {kind}: {f['examples_per_operation']} examples per operation; operations "
                f"{f.get('operations', '?')}; test cases {f.get('test_cases', '?')}; schemathesis's warnings: "
                f"{warnings}."
            )
    return [*out, ""]


def fault_lines(fig: dict) -> list[str]:
    out = ["### Faults", ""]
    for kind in ("sqlite", "postgresql"):
        rounds = [v for k, v in sorted(fig.items()) if k.startswith(f"sigkill_{kind}_")]
        if rounds:
            out.append(
                f"- SIGKILL, {kind}: {len(rounds)} rounds of {rounds[0]['writers']} writers; acknowledged "
                f"{sum(r['acknowledged'] for r in rounds)}, unanswered at the kill "
                f"{sum(r['unanswered'] for r in rounds)} (of which committed before the kill: "
                f"{sum(r['committed_but_unanswered'] for r in rounds)}); after restart and replay, submissions == "
                f"acknowledged + replayed in every round, sum of counts == submissions, size <= k_max."
            )
    for mode in ("fast", "immediate"):
        f = fig.get(f"postgres_outage_{mode}")
        if f:
            during = ", ".join(f"{n} x {s}" for s, n in sorted(f["answers_during_outage"].items()))
            out.append(
                f"- PostgreSQL stopped (`pg_ctl stop -m {mode}`) for {f['outage_s']:.0f} s under 4 writers + 2 "
                f"bridgers + the SDK: answers while down {during}; other errors {f['errors']}; first success "
                f"{f['recovered_s'] * 1000:.0f} ms after the database was back, no server restart; "
                f"acknowledged {f['acknowledged']} == submissions {f['submissions']}."
            )
    hung = fig.get("hung_database")
    if hung:
        answered = ", ".join(f"{path} {s} s" for path, s in hung["answered_s"].items())
        out.append(
            f"- PostgreSQL paused (SIGSTOP) under a {hung['deadline_s']:.0f} s request deadline: answered 503 in "
            f"{answered}; /healthz in at most {hung['healthz_s_max']} s; service back after SIGCONT."
        )
    return [*out, ""]


def growth_lines(fig: dict) -> list[str]:
    out = []
    for kind in ("sqlite", "postgresql"):
        f = fig.get(f"simulated_year_{kind}")
        if f:
            out.append(
                f"- A simulated year of one busy library, {kind}: bridge counts at most {f['bridge_count_rows_most']} "
                f"rows of {f['bridge_count_rows_written']} written; events at most {f['event_rows_most']} of "
                f"{f['event_rows_written']}; the console's daily totals right every month."
            )
    return ["", "### Growth", "", *out, ""] if out else []


def flap_lines(fig: dict) -> list[str]:
    f = fig.get("flapping_server")
    if not f:
        return []
    sources = ", ".join(f"{s} {n}" for s, n in sorted(f["bridges_by_source"].items()))
    b = f["bridge_ms"]
    return [
        "### Flapping server",
        "",
        f"- {f['agents']} agents for {f['seconds']:.0f} s; the server was SIGKILLed {f['kills']} times and restarted; "
        f"{f['queued']} submissions queued, {f['landed']} landed, {f['duplicates']} duplicates; every landed prompt "
        f"matches one queued prompt. Bridges by source: {sources}; bridge latency p50 {b['p50']} ms, "
        f"p99 {b['p99']} ms, max {b['max']} ms (`none`: the library was still empty). The remote attempt is cut "
        "at 50 ms, after which the agent bridges from its copy; the agents run with one BLAS thread (see "
        "*One BLAS thread on robots* above).",
        "",
    ]


def load_lines(fig: dict) -> list[str]:
    f = fig.get("load")
    if not f:
        return []
    lat, rss = f["latency_ms"], f["rss_mb"]
    return [
        "### Load",
        "",
        f"- {f['agents']} agents for {f['seconds']:.0f} s against {f['servers']} server processes over one "
        f"PostgreSQL (library k_max {f['library']['k_max']}, C = {f['library']['dim']}, L = "
        f"{f['library']['prompt_len']}, prefilled to {f['library']['prefilled']}); {f['think_ms']:.0f} ms think "
        f"time, {f['submit_share']:.0%} submissions. Load generator, both servers and PostgreSQL share the "
        "machine's 2 cores.",
        f"- {f['requests']['bridge']} bridges + {f['requests']['submit']} submissions = {f['throughput_rps']} req/s; "
        f"errors {f['errors']}; invariant violations {f['violations']} over {f['checks']} checks.",
        "",
        "| | p50 ms | p99 ms | p99 first window | p99 last window |",
        "|---|---:|---:|---:|---:|",
        *(
            f"| {kind} | {lat[kind]['p50']} | {lat[kind]['p99']} | {lat[kind]['p99_start']} | {lat[kind]['p99_end']} |"
            for kind in ("bridge", "submit")
        ),
        "",
        f"- RSS per server process, MB: start {rss['start']}, end {rss['end']}.",
    ]


def plot(fig: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    load = fig.get("load")
    if not load:
        return
    series = load["series"]["per_second"]
    t = [row["t"] for row in series]
    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    for kind, colour in (("bridge", "tab:blue"), ("submit", "tab:orange")):
        axes[0].plot(t, [row[kind]["p99_ms"] for row in series], label=f"{kind} p99", color=colour)
        axes[0].plot(t, [row[kind]["p50_ms"] for row in series], "--", label=f"{kind} p50", color=colour)
        axes[1].plot(t, [row[kind]["n"] for row in series], label=kind, color=colour)
    axes[0].set(title="latency per second", xlabel="s", ylabel="ms")
    axes[1].set(title="requests per second", xlabel="s", ylabel="requests")
    rss_t = [sample[0] for sample in load["series"]["rss_kb"]]
    for i in range(load["servers"]):
        axes[2].plot(rss_t, [sample[1][i] / 1024 for sample in load["series"]["rss_kb"]], label=f"server {i + 1}")
    axes[2].set(title="RSS per server process", xlabel="s", ylabel="MB")
    axes[2].set_ylim(bottom=0)
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    figure.suptitle(f"{load['agents']} agents, {load['servers']} servers over one PostgreSQL ({COMMAND})")
    figure.tight_layout()
    figure.savefig(PLOT, dpi=110)
    plt.close(figure)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--render-only", action="store_true", help="re-render from reports/reliability.json")
    parser.add_argument("--reduced", action="store_true", help="the CI counts, to check the script quickly")
    args = parser.parse_args()
    REPORTS.mkdir(exist_ok=True)
    if not args.render_only:
        junit = REPORTS / ".reliability-junit.xml"
        FIGURES.unlink(missing_ok=True)
        wall = run_tests(junit, full=not args.reduced)
        if not FIGURES.exists():
            print("the run recorded no figures (did pytest start?)", file=sys.stderr)
            return 1
        data = json.loads(FIGURES.read_text())
        data["tests"], data["wall_s"] = read_junit(junit), wall
        FIGURES.write_text(json.dumps(data, indent=1, sort_keys=True))
    data = json.loads(FIGURES.read_text())
    plot(data["figures"])
    write_section(render(data), name="figures", path=ROOT / "RELIABILITY.md")
    failed = sum(r["failed"] for r in data["tests"].values())
    print(f"RELIABILITY.md and {PLOT.relative_to(ROOT)} written; {failed} test cases failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
