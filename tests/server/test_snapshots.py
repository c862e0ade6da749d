"""Snapshots: a library put back bit for bit, atomically under concurrent writers; automatic
snapshots before merge, import and k_max cuts, kept under the retention."""

from __future__ import annotations

import threading

from tests.support.bodies import asset_body, make_library


def assets(admin, name):
    items = admin.get(f"/v1/libraries/{name}/assets", params={"include": "tensors", "limit": 500}).json()["items"]
    return sorted(
        (a["id"], a["count"], a["uncertainty"], a["prompt"]["b64"], a["mean"]["b64"], a["std"]["b64"]) for a in items
    )


def settings_of(admin, name):
    lib = admin.get(f"/v1/libraries/{name}").json()
    return {k: lib[k] for k in ("k_max", "lam", "tau", "merge_rule", "admission", "submissions", "size")}


def source(admin, name):
    r = admin.get(f"/v1/libraries/{name}/source-stats")
    return r.status_code, r.json().get("layers"), r.json().get("actions")


def test_restore_puts_assets_settings_and_source_back_and_can_be_undone(admin, lib_name, rng):
    make_library(admin, lib_name, k_max=6)
    for _ in range(4):
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    first = {"layers": [{"mean": [0.0] * 8, "std": [1.0] * 8}], "actions": [0.5, 0.5]}
    admin.put(f"/v1/libraries/{lib_name}/source-stats", json=first)
    saved, saved_settings, saved_source = assets(admin, lib_name), settings_of(admin, lib_name), source(admin, lib_name)
    snap = admin.post(f"/v1/libraries/{lib_name}/snapshots")
    assert snap.status_code == 201 and snap.json()["reason"] == "manual" and snap.json()["size"] == 4
    # the library moves on: more assets, a merge, new settings and source statistics
    for _ in range(4):
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    admin.patch(f"/v1/libraries/{lib_name}", json={"tau": 0.2, "admission": {"max_prompt_norm": 50.0}})
    then = {"layers": [{"mean": [1.0] * 8, "std": [2.0] * 8}], "actions": [0.2, 0.8]}
    admin.put(f"/v1/libraries/{lib_name}/source-stats", json=then)
    changed, version = assets(admin, lib_name), admin.get(f"/v1/libraries/{lib_name}").json()["version"]
    r = admin.post(f"/v1/libraries/{lib_name}/snapshots/{snap.json()['id']}/restore")
    assert r.status_code == 200, r.text
    assert r.json()["version"] == version + 1
    assert assets(admin, lib_name) == saved
    assert settings_of(admin, lib_name) == saved_settings and source(admin, lib_name) == saved_source
    event = admin.get(f"/v1/libraries/{lib_name}/events").json()["items"][-1]
    assert event["kind"] == "restored" and event["detail"]["snapshot"] == snap.json()["id"]
    # what the restore replaced was kept: restoring that undoes the restore
    listed = admin.get(f"/v1/libraries/{lib_name}/snapshots").json()
    assert [s["reason"] for s in listed] == ["before_restore", "manual"]
    undo = admin.post(f"/v1/libraries/{lib_name}/snapshots/{listed[0]['id']}/restore")
    assert undo.status_code == 200 and assets(admin, lib_name) == changed
    assert admin.get(f"/v1/libraries/{lib_name}").json()["tau"] == 0.2


def test_unknown_snapshots_are_404_and_change_nothing(admin, lib_name, rng):
    make_library(admin, lib_name)
    make_library(admin, lib_name + "-b")
    theirs = admin.post(f"/v1/libraries/{lib_name}-b/snapshots").json()["id"]
    admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    before = admin.get(f"/v1/libraries/{lib_name}").json()
    for method, path in [
        ("GET", f"/v1/libraries/{lib_name}/snapshots/snp_nope"),
        ("POST", f"/v1/libraries/{lib_name}/snapshots/snp_nope/restore"),
        ("POST", f"/v1/libraries/{lib_name}/snapshots/{theirs}/restore"),  # another library's
        ("DELETE", f"/v1/libraries/{lib_name}/snapshots/{theirs}"),
        ("POST", f"/v1/libraries/{lib_name}-none/snapshots"),
    ]:
        r = admin.request(method, path)
        assert r.status_code == 404, (method, path, r.text)
    assert admin.get(f"/v1/libraries/{lib_name}").json() == before
    assert admin.delete(f"/v1/libraries/{lib_name}-b/snapshots/{theirs}").status_code == 204
    assert admin.get(f"/v1/libraries/{lib_name}-b/snapshots").json() == []


def test_automatic_snapshots_before_merge_import_and_a_k_max_cut_are_kept_under_the_retention(tmp_path, rng):
    from assetbridge.server.settings import Settings
    from tests.support.live import ADMIN_KEY, LiveServer

    live = LiveServer(Settings(database_url=f"sqlite:///{tmp_path}/s.db", admin_key=ADMIN_KEY, snapshot_retention=2))
    live.start()
    try:
        with live.client() as admin:
            make_library(admin, "a", k_max=8)
            make_library(admin, "b", k_max=8)
            for _ in range(3):
                admin.post("/v1/libraries/a/assets", json=asset_body(rng))
                admin.post("/v1/libraries/b/assets", json=asset_body(rng))
            admin.post("/v1/libraries/a/merge", json={"sources": ["b"]})
            reasons = [s["reason"] for s in admin.get("/v1/libraries/a/snapshots").json()]
            assert reasons == ["before_merge"]
            admin.post("/v1/libraries/a/import", content=admin.get("/v1/libraries/b/export").content)
            admin.patch("/v1/libraries/a", json={"tau": 0.3})  # no cut: no snapshot
            before_cut = assets(admin, "a")
            admin.patch("/v1/libraries/a", json={"k_max": 2})
            listed = admin.get("/v1/libraries/a/snapshots").json()
            assert [s["reason"] for s in listed] == ["before_k_max", "before_import"]  # the oldest one dropped
            manual = admin.post("/v1/libraries/a/snapshots").json()
            admin.patch("/v1/libraries/a", json={"k_max": 1})
            listed = admin.get("/v1/libraries/a/snapshots").json()
            assert [s["reason"] for s in listed] == ["before_k_max", "manual", "before_k_max"]
            assert manual["id"] in {s["id"] for s in listed}  # manual snapshots are not under the retention
            # the first k_max cut can be undone: the library is back as it was before it
            assert admin.post(f"/v1/libraries/a/snapshots/{listed[-1]['id']}/restore").json()["size"] == 8
            assert assets(admin, "a") == before_cut
    finally:
        live.stop()


def test_a_restore_is_atomic_under_concurrent_writers(server, admin, lib_name, rng):
    """Writers submit while the library is restored: afterwards it holds exactly the snapshot's
    assets plus those added after the restore, and its counts add up."""
    make_library(admin, lib_name, k_max=4096)
    for _ in range(5):
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    snap = admin.post(f"/v1/libraries/{lib_name}/snapshots").json()
    saved = {a[0] for a in assets(admin, lib_name)}
    stop = threading.Event()
    bodies = [asset_body(rng) for _ in range(400)]

    def writer(k):
        with server.client() as c:
            for i in range(k, len(bodies), 3):
                if stop.is_set():
                    return
                c.post(f"/v1/libraries/{lib_name}/assets", json=bodies[i])

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    while admin.get(f"/v1/libraries/{lib_name}").json()["size"] < 20:
        pass
    restored = admin.post(f"/v1/libraries/{lib_name}/snapshots/{snap['id']}/restore")
    assert restored.status_code == 200, restored.text
    stop.set()
    for t in threads:
        t.join()
    events, cursor = [], None
    while True:
        page = admin.get(
            f"/v1/libraries/{lib_name}/events", params={"limit": 500, **({"cursor": cursor} if cursor else {})}
        ).json()
        events += page["items"]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    at = next(i for i, e in enumerate(events) if e["kind"] == "restored")
    after = {e["detail"]["asset_id"] for e in events[at:] if e["kind"] == "asset_added"}
    before = {e["detail"]["asset_id"] for e in events[:at] if e["kind"] == "asset_added"} - saved
    assert before, "no writer landed between the snapshot and the restore: the test proved nothing"
    held = {a[0] for a in assets(admin, lib_name)}
    assert held == saved | after
    lib = admin.get(f"/v1/libraries/{lib_name}").json()
    assert lib["submissions"] == sum(a[1] for a in assets(admin, lib_name)) == 5 + len(after)


def test_the_command_line_takes_lists_restores_and_deletes_snapshots(server, admin, lib_name, rng):
    import json
    import os
    import subprocess
    import sys

    from tests.support.live import ADMIN_KEY

    def cli(*args):
        env = {**os.environ, "ASSETBRIDGE_URL": server.url, "ASSETBRIDGE_API_KEY": ADMIN_KEY}
        return subprocess.run(
            [sys.executable, "-m", "assetbridge.server.cli", "snapshots", *args],
            capture_output=True,
            text=True,
            env=env,
        )

    make_library(admin, lib_name)
    admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    saved = assets(admin, lib_name)
    made = cli("create", lib_name)
    assert made.returncode == 0, made.stderr
    snap = json.loads(made.stdout)
    admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    assert [s["id"] for s in json.loads(cli("list", lib_name).stdout)] == [snap["id"]]
    restored = cli("restore", lib_name, snap["id"])
    assert restored.returncode == 0 and json.loads(restored.stdout)["size"] == 1
    assert assets(admin, lib_name) == saved
    assert cli("delete", lib_name, snap["id"]).returncode == 0
    missing = cli("restore", lib_name, snap["id"])
    assert missing.returncode == 6 and "not found" in missing.stderr  # EXIT["not_found"] (docs/cli.md)
