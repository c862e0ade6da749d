"""One broken or compromised agent key cannot wreck a shared library: per-key rate limits,
per-library admission checks, and a key's contributions found and removed."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.bodies import asset_body, make_library


def state(admin, name):
    lib = admin.get(f"/v1/libraries/{name}").json()
    items = admin.get(f"/v1/libraries/{name}/assets", params={"include": "tensors"}).json()["items"]
    return lib["version"], lib["size"], lib["submissions"], [(a["id"], a["count"], a["prompt"]["b64"]) for a in items]


def agent_key(admin, *libraries):
    return admin.post("/v1/keys", json={"role": "agent", "libraries": list(libraries) or None}).json()


def test_a_library_refuses_a_flooding_key_with_429_and_retry_after(server, admin, lib_name, rng):
    make_library(admin, lib_name, admission={"submit_rate_per_minute": 3})
    flooder, other = agent_key(admin, lib_name), agent_key(admin, lib_name)
    with server.client(flooder["key"]) as bad, server.client(other["key"]) as good:
        assert [bad.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).status_code for _ in range(3)] == [
            201
        ] * 3
        before = state(admin, lib_name)
        counted = _refusals(admin)
        r = bad.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
        assert r.status_code == 429 and lib_name in r.json()["detail"] and "3 per key per minute" in r.json()["detail"]
        assert 1 <= int(r.headers["Retry-After"]) <= 60
        assert state(admin, lib_name) == before  # a refused flood changes nothing
        # once refused, the key is refused before its body is read: even a body that is not JSON gets 429
        junk = bad.post(
            f"/v1/libraries/{lib_name}/assets", content=b"not json", headers={"Content-Type": "application/json"}
        )
        assert junk.status_code == 429 and junk.headers["Retry-After"].isdigit()
        assert "over the submission limit" in junk.json()["detail"]
        # both refusals are in /metrics: the library's own and the gate's, under the submission route
        refused, routed = (a - b for a, b in zip(_refusals(admin), counted, strict=True))
        assert (refused, routed) == (2, 2)
        # the limit is per key: another agent and the admin still submit
        assert good.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).status_code == 201
        for _ in range(4):
            assert admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).status_code == 201
    # an admin raises the library's limit and the key may submit again
    r = admin.patch(f"/v1/libraries/{lib_name}", json={"admission": {"submit_rate_per_minute": 10}})
    assert r.status_code == 200 and r.json()["admission"]["submit_rate_per_minute"] == 10
    with server.client(flooder["key"]) as bad:
        assert bad.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).status_code == 201


def test_the_server_default_rate_applies_where_a_library_sets_none(tmp_path, rng):
    from assetbridge.client import AssetBridgeClient, RateLimited
    from assetbridge.server.settings import Settings
    from tests.support.live import ADMIN_KEY, LiveServer

    live = LiveServer(
        Settings(database_url=f"sqlite:///{tmp_path}/rate.db", admin_key=ADMIN_KEY, submit_rate_per_minute=2)
    )
    live.start()
    try:
        with live.client() as admin:
            make_library(admin, "r")
            assert admin.get("/v1/libraries/r").json()["admission"]["submit_rate_per_minute"] is None
            key = agent_key(admin, "r")
        with AssetBridgeClient(live.url, key["key"], retries=0) as agent:
            prompt = rng.normal(size=(2, 8))
            for _ in range(2):
                agent.submit_asset("r", prompt, np.zeros(8), np.ones(8), 0.5)
            with pytest.raises(RateLimited) as caught:
                agent.submit_asset("r", prompt, np.zeros(8), np.ones(8), 0.5)
            assert caught.value.retry_after is not None and caught.value.retry_after >= 1
    finally:
        live.stop()


@pytest.mark.parametrize(
    ("check", "value", "body"),
    [
        ("max_prompt_norm", 1.0, {"prompt": [[3.0] * 8, [0.0] * 8]}),
        ("max_source_w2", 0.5, {"mean": [2.0] * 8}),
        ("min_uncertainty", 0.1, {"uncertainty": 0.05}),
        ("max_uncertainty", 1.0, {"uncertainty": 1.5}),
    ],
)
def test_each_admission_check_refuses_with_422_naming_it_and_records_the_refusal(
    server, admin, lib_name, rng, check, value, body
):
    make_library(admin, lib_name, admission={check: value})
    admin.put(f"/v1/libraries/{lib_name}/source-stats", json={"layers": [{"mean": [0.0] * 8, "std": [1.0] * 8}]})
    key = agent_key(admin, lib_name)
    passing = asset_body(rng, uncertainty=0.5)
    passing.update(prompt=[[0.1] * 8, [0.0] * 8], mean=[0.05] * 8, std=[1.0] * 8)
    with server.client(key["key"]) as agent:
        assert agent.post(f"/v1/libraries/{lib_name}/assets", json=passing).status_code == 201
        before = state(admin, lib_name)
        r = agent.post(f"/v1/libraries/{lib_name}/assets", json={**passing, **body})
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert item["type"] == f"admission.{check}" and item["loc"] == ["body"], item
    assert state(admin, lib_name) == before
    refused = [e for e in admin.get(f"/v1/libraries/{lib_name}/events").json()["items"] if e["kind"] == "asset_refused"]
    assert [(e["actor"], e["detail"]["check"]) for e in refused] == [(key["id"], check)]


def test_a_w2_check_without_source_statistics_refuses_and_bad_settings_are_422(admin, lib_name, rng):
    make_library(admin, lib_name, admission={"max_source_w2": 1.0})
    r = admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    assert r.status_code == 422 and "source statistics" in r.json()["detail"][0]["msg"]
    for bad, field in [
        ({"max_prompt_norm": -1}, "max_prompt_norm"),
        ({"min_uncertainty": 2, "max_uncertainty": 1}, None),
        ({"submit_rate_per_minute": 0}, "submit_rate_per_minute"),
        ({"max_norm": 1}, "max_norm"),
    ]:
        r = admin.patch(f"/v1/libraries/{lib_name}", json={"admission": bad})
        assert r.status_code == 422, (bad, r.text)
        if field:
            assert r.json()["detail"][0]["loc"][-1] == field, r.json()
    assert admin.get(f"/v1/libraries/{lib_name}").json()["admission"]["max_source_w2"] == 1.0  # unchanged


def test_a_keys_contributions_are_listed_and_its_unmixed_assets_removed(server, admin, lib_name, rng):
    make_library(admin, lib_name, k_max=3)
    bad, good = agent_key(admin, lib_name), agent_key(admin, lib_name)
    with server.client(bad["key"]) as b, server.client(good["key"]) as g:
        own = [b.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).json()["asset"]["id"] for _ in range(2)]
        theirs = g.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).json()["asset"]["id"]
        merged = b.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).json()  # full: merges into one
    assert merged["action"] == "merged"
    into = merged["asset"]["id"]
    seen = admin.get(f"/v1/libraries/{lib_name}/contributions", params={"key_id": bad["id"]}).json()
    assert seen["submissions"] == 3 and seen["refused"] == 0 and seen["merges"] == seen["imports"] == 0
    assert seen["mixed"] == [into]
    assert seen["own"] == [a for a in own if a != into]
    before = admin.get(f"/v1/libraries/{lib_name}").json()
    r = admin.delete(f"/v1/libraries/{lib_name}/contributions", params={"key_id": bad["id"]})
    assert r.status_code == 200 and r.json()["removed"] == len(seen["own"]) and r.json()["own"] == []
    assert r.json()["mixed"] == [into]
    ids = {a["id"] for a in admin.get(f"/v1/libraries/{lib_name}/assets").json()["items"]}
    assert ids == {theirs, into}
    after = admin.get(f"/v1/libraries/{lib_name}").json()
    assert after["version"] == before["version"] + 1
    event = admin.get(f"/v1/libraries/{lib_name}/events").json()["items"][-1]
    assert event["kind"] == "contributions_removed" and event["detail"]["key_id"] == bad["id"]
    # nothing of the other key's is touched; removing again removes nothing and changes nothing
    assert admin.get(f"/v1/libraries/{lib_name}/contributions", params={"key_id": good["id"]}).json()["own"] == [theirs]
    again = admin.delete(f"/v1/libraries/{lib_name}/contributions", params={"key_id": bad["id"]}).json()
    assert again["removed"] == 0 and admin.get(f"/v1/libraries/{lib_name}").json()["version"] == after["version"]
    assert admin.get(f"/v1/libraries/{lib_name}/contributions", params={"key_id": "no such"}).status_code == 422


@pytest.mark.slow
def test_a_flooding_key_changes_at_most_its_rate_and_others_keep_bridging(tmp_path, rng, figures):
    """One agent key submits as fast as two threads can send while other agents bridge: it lands
    at most its per-minute limit. The others' bridge latency, quiet and under the flood, is
    recorded (RELIABILITY.md), not asserted."""
    import threading
    import time

    from tests.support.live import ServerProcess
    from tests.support.scale import scaled

    limit, seconds = 30, scaled(4.0, 15.0)
    server = ServerProcess(f"sqlite:///{tmp_path}/flood.db").start()
    try:
        with server.client() as admin:
            make_library(admin, "f", k_max=64, admission={"submit_rate_per_minute": limit})
            for _ in range(16):
                admin.post("/v1/libraries/f/assets", json=asset_body(rng))
            flooder = agent_key(admin, "f")
            reader = agent_key(admin, "f")
        query = {"mean": [0.0] * 8, "std": [1.0] * 8}

        def bridge_latencies(stop: threading.Event, out: list) -> None:
            with server.client(reader["key"]) as c:
                while not stop.is_set():
                    began = time.perf_counter()
                    assert c.post("/v1/libraries/f/bridge", json=query).status_code == 200
                    out.append(time.perf_counter() - began)

        def phase(flood: bool) -> tuple[list, dict]:
            stop, latencies, statuses = threading.Event(), [], {}
            bodies = [asset_body(np.random.default_rng(i)) for i in range(64)]

            def flood_loop() -> None:
                with server.client(flooder["key"]) as c:
                    i = 0
                    while not stop.is_set():
                        status = c.post("/v1/libraries/f/assets", json=bodies[i % 64]).status_code
                        statuses[status] = statuses.get(status, 0) + 1
                        i += 1

            threads = [threading.Thread(target=bridge_latencies, args=(stop, latencies)) for _ in range(2)]
            threads += [threading.Thread(target=flood_loop) for _ in range(2 if flood else 0)]
            for t in threads:
                t.start()
            time.sleep(seconds)
            stop.set()
            for t in threads:
                t.join()
            return latencies, statuses

        quiet, _ = phase(flood=False)
        loud, statuses = phase(flood=True)
        with server.client() as admin:
            seen = admin.get("/v1/libraries/f/contributions", params={"key_id": flooder["id"]}).json()
    finally:
        server.stop()
    assert seen["submissions"] <= limit and statuses.get(201, 0) == seen["submissions"] <= limit
    assert statuses.get(429, 0) > 0 and set(statuses) <= {201, 429}

    def p99(xs):
        return float(np.percentile(np.asarray(xs) * 1000, 99))

    figures(
        "flood",
        limit_per_minute=limit,
        seconds=seconds,
        flood_requests=sum(statuses.values()),
        accepted=statuses.get(201, 0),
        refused_429=statuses.get(429, 0),
        bridge_p99_ms_quiet=round(p99(quiet), 2),
        bridge_p99_ms_flood=round(p99(loud), 2),
        bridge_p99_ratio=round(p99(loud) / p99(quiet), 2),
    )


def _refusals(client) -> tuple[float, float]:
    """(submissions refused as rate_limited, 429 answers counted under the submission route) from /metrics."""
    import re

    text = client.get("/metrics").text
    refused = re.search(r'^assetbridge_submissions_refused_total\{reason="rate_limited"\} (\S+)$', text, re.M)
    routed = re.findall(
        r'^assetbridge_requests_total\{method="POST",route="/v1/libraries/\{name\}/assets",status="429"\} (\S+)$',
        text,
        re.M,
    )
    return (float(refused.group(1)) if refused else 0.0, sum(map(float, routed)))
