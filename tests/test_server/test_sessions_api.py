"""The sessions catalogue over HTTP and on the command line: list, inspect, download,
delete; damaged files and ids that try to leave the directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import datetime

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from support.sessions import hand_driven_session, scripted_session

from server.web.sessions_api import make_router
from sessions import recording
from sessions.catalogue import (
    Catalogue,
    InvalidSessionIdError,
    SessionNotFoundError,
    new_session_path,
    session_path,
)
from sessions.reader import SessionError


@pytest.fixture()
def sessions_dir(tmp_path):
    directory = tmp_path / "sessions"
    directory.mkdir()
    scripted_session(directory / "20250101-100000-fixed.mcap", "fixed")
    hand_driven_session(directory / "20250101-110000-live.mcap", steps=40)
    (directory / "20250101-120000-broken.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    (directory / "notes.txt").write_text("not a session")
    return directory


@pytest.fixture()
def client(sessions_dir):
    app = FastAPI()
    app.include_router(make_router(sessions_dir))
    with TestClient(app) as test_client:
        yield test_client


def test_list_shows_sessions_and_damaged_files(client, sessions_dir):
    response = client.get("/api/sessions")
    assert response.status_code == 200
    body = response.json()
    assert body["dir"] == str(sessions_dir)
    by_id = {e["id"]: e for e in body["sessions"]}
    assert set(by_id) == {"20250101-100000-fixed", "20250101-110000-live",
                          "20250101-120000-broken"}
    fixed = by_id["20250101-100000-fixed"]
    assert fixed["status"] == "ok" and fixed["strategy"] == "fixed"
    assert fixed["duration_s"] > 0 and fixed["peak_force_mN"] > 0
    assert fixed["scenario"] == "phantom-master-slave" and fixed["created"]
    live = by_id["20250101-110000-live"]
    assert live["strategy"] == "adaptive+airs" and live["samples"] == 40
    broken = by_id["20250101-120000-broken"]
    assert broken["status"] == "damaged" and "recover" in broken["error"]


def test_inspect_download_delete(client, sessions_dir):
    inspected = client.get("/api/sessions/20250101-100000-fixed")
    assert inspected.status_code == 200
    body = inspected.json()
    assert body["samples"] == body["metrics"]["steps"]
    assert {"topic": "/tf", "schema": "foxglove.FrameTransform",
            "messages": body["channels"][2]["messages"]} in body["channels"]
    assert body["metrics"]["strategy"] == "fixed"

    download = client.get("/api/sessions/20250101-100000-fixed/download")
    assert download.status_code == 200
    assert download.content == (sessions_dir / "20250101-100000-fixed.mcap").read_bytes()
    assert "20250101-100000-fixed.mcap" in download.headers["content-disposition"]

    deleted = client.delete("/api/sessions/20250101-100000-fixed")
    assert deleted.status_code == 200 and deleted.json() == {"deleted": "20250101-100000-fixed"}
    assert not (sessions_dir / "20250101-100000-fixed.mcap").exists()
    assert client.get("/api/sessions/20250101-100000-fixed").status_code == 404
    assert client.delete("/api/sessions/20250101-100000-fixed").status_code == 404
    ids = [e["id"] for e in client.get("/api/sessions").json()["sessions"]]
    assert "20250101-100000-fixed" not in ids and len(ids) == 2


def test_damaged_file_gives_a_clear_error(client):
    response = client.get("/api/sessions/20250101-120000-broken")
    assert response.status_code == 422
    assert "sessions recover" in response.json()["detail"]
    assert client.get("/api/sessions").status_code == 200


@pytest.mark.parametrize("bad_id", ["..", "..%2F..%2Fetc%2Fpasswd", "%2e%2e", ".hidden",
                                    "a..b", "x%00y", "%2Ftmp%2Fx"])
def test_ids_that_leave_the_directory_are_refused(client, tmp_path, bad_id):
    outside = tmp_path / "outside.mcap"
    outside.write_bytes(b"secret")
    for method in (client.get, client.delete):
        response = method(f"/api/sessions/{bad_id}")
        assert response.status_code in (400, 404, 405)
        response = client.get(f"/api/sessions/{bad_id}/download")
        assert response.status_code in (400, 404)
        assert b"secret" not in response.content
    assert outside.exists()


def test_symlink_out_of_the_directory_is_refused(sessions_dir, tmp_path):
    outside = tmp_path / "elsewhere.mcap"
    scripted_session(outside)  # a readable session, only not in the directory
    os.symlink(outside, sessions_dir / "link.mcap")
    os.symlink(sessions_dir / "20250101-100000-fixed.mcap", sessions_dir / "alias.mcap")
    listed = {e["id"] for e in Catalogue(sessions_dir).list()}
    assert "link" not in listed and "alias" in listed  # a link inside it may stay
    with pytest.raises(InvalidSessionIdError):
        session_path(sessions_dir, "link")
    with pytest.raises(InvalidSessionIdError):
        session_path(sessions_dir, "../elsewhere")
    with pytest.raises(SessionNotFoundError):
        session_path(sessions_dir, "nothing-here")


def flipped_copies(source, directory, count=40):
    """Copies of `source` in `directory`, each with one bit flipped, spread over the
    file from its first byte to its last."""
    data = source.read_bytes()
    directory.mkdir()
    for i in range(count):
        offset = i * (len(data) - 1) // (count - 1)
        flipped = bytearray(data)
        flipped[offset] ^= 1 << (i % 8)
        (directory / f"flip-{offset:07d}.mcap").write_bytes(bytes(flipped))
    return directory


def listed_and_inspected(directory):
    """{id: (listing status, whether inspect reads it)}."""
    catalogue = Catalogue(directory)
    out = {}
    for entry in catalogue.list():
        try:
            catalogue.inspect(entry["id"])
            readable = True
        except SessionError:
            readable = False
        out[entry["id"]] = (entry["status"], readable)
    return out


def test_a_bit_flipped_file_is_listed_damaged_as_inspect_refuses_it(sessions_dir, tmp_path):
    found = listed_and_inspected(flipped_copies(sessions_dir / "20250101-110000-live.mcap",
                                                tmp_path / "flipped"))
    assert len(found) == 40
    assert set(found.values()) == {("damaged", False)}, found  # every flip is caught


def test_files_without_a_data_checksum_list_as_they_inspect(tmp_path, monkeypatch):
    """Sessions recorded before the data section's checksum was kept: the listing checks
    each chunk's instead, and says "ok" exactly for the files inspect reads."""
    class WriterOfOld(recording.Writer):
        def __init__(self, *args, **options):
            super().__init__(*args, **{**options, "enable_data_crcs": False})

    monkeypatch.setattr(recording, "Writer", WriterOfOld)
    hand_driven_session(tmp_path / "old.mcap", steps=40)
    found = listed_and_inspected(flipped_copies(tmp_path / "old.mcap", tmp_path / "flipped"))
    assert all((status == "ok") == readable for status, readable in found.values()), found
    assert sum(status == "damaged" for status, _ in found.values()) > 30


def test_active_recordings_are_marked_and_protected(sessions_dir):
    active = sessions_dir / "20250101-110000-live.mcap"
    app = FastAPI()
    app.include_router(make_router(sessions_dir, active_paths=lambda: [active]))
    with TestClient(app) as client:
        entries = {e["id"]: e for e in client.get("/api/sessions").json()["sessions"]}
        assert entries["20250101-110000-live"]["status"] == "recording"
        assert client.delete("/api/sessions/20250101-110000-live").status_code == 409
        assert active.exists()


def test_the_session_being_replayed_is_not_deleted(sessions_dir):
    replayed: list[str | None] = ["20250101-110000-live"]
    app = FastAPI()
    app.include_router(make_router(sessions_dir, replaying=lambda: replayed[0]))
    with TestClient(app) as client:
        refused = client.delete("/api/sessions/20250101-110000-live")
        assert refused.status_code == 409 and "being replayed" in refused.text
        assert (sessions_dir / "20250101-110000-live.mcap").exists()
        replayed[0] = None  # the replay left
        assert client.delete("/api/sessions/20250101-110000-live").status_code == 200
        assert not (sessions_dir / "20250101-110000-live.mcap").exists()


def test_resim_endpoint_overlays_force_traces(client):
    same = client.post("/api/sessions/20250101-110000-live/resim", json={})
    assert same.status_code == 200
    body = same.json()
    assert body["identical"] is True
    overlay = body["overlay"]
    assert overlay["original_force_mN"] == overlay["rerun_force_mN"]
    assert len(overlay["time_s"]) == 40
    other = client.post("/api/sessions/20250101-110000-live/resim",
                        json={"strategy": "fixed", "set": ["beta_mN=10"]})
    assert other.status_code == 200 and other.json()["identical"] is False
    for overrides, words in ((["beta_mN"], "key=value"),
                             (["safety.force_limit_mN=-1"], "safety.force_limit_mN"),
                             (["l_r=nan"], "l_r")):
        bad = client.post("/api/sessions/20250101-110000-live/resim", json={"set": overrides})
        assert bad.status_code == 400, bad.text
        assert words in bad.json()["detail"] and "\n" not in bad.json()["detail"]
    former = client.post("/api/sessions/20250101-110000-live/resim", json={"beta_mN": 50})
    assert former.status_code == 422 and "beta_mN=50" in former.text


def test_new_session_paths_are_fresh_and_tidy(tmp_path):
    when = datetime(2025, 3, 4, 5, 6, 7)
    first = new_session_path(tmp_path / "new", "beta 50 / test", now=when)
    second = new_session_path(tmp_path / "new", "beta 50 / test", now=when)
    assert first.name == "20250304-050607-beta-50-test.mcap"
    assert second.name == "20250304-050607-beta-50-test-2.mcap"
    assert session_path(tmp_path / "new", "20250304-050607-beta-50-test") == first


def test_catalogue_caches_and_sees_changes(sessions_dir):
    catalogue = Catalogue(sessions_dir)
    first = catalogue.list()
    assert catalogue.list() == first
    (sessions_dir / "20250101-120000-broken.mcap").unlink()
    assert len(catalogue.list()) == len(first) - 1


def _rcm(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True,
                          text=True, env=env)


@pytest.mark.slow  # a subprocess of the command line: its imports take seconds
def test_sessions_list_and_inspect_on_the_command_line(sessions_dir):
    listed = _rcm("sessions", "list", "--dir", str(sessions_dir), "--json")
    assert listed.returncode == 0, listed.stderr
    assert len(json.loads(listed.stdout)["sessions"]) == 3
    env = {**os.environ, "RCM_SESSIONS_DIR": str(sessions_dir)}
    text = _rcm("sessions", "list", env=env)
    assert text.returncode == 0 and "20250101-100000-fixed" in text.stdout
    assert "damaged" in text.stdout

    inspected = _rcm("sessions", "inspect", str(sessions_dir / "20250101-100000-fixed.mcap"),
                     "--json")
    assert inspected.returncode == 0, inspected.stderr
    body = json.loads(inspected.stdout)
    assert body["duration_s"] > 0
    assert {row["topic"] for row in body["channels"]} == {"/rcm/sample", "/rcm/event", "/tf",
                                                          "/scene"}
    for row in body["channels"]:
        assert set(row) == {"topic", "schema", "messages"}
    assert body["metrics"]["steps"] == body["samples"]
    by_id = _rcm("sessions", "inspect", "20250101-110000-live", env=env)
    assert by_id.returncode == 0 and "foxglove.SceneUpdate" in by_id.stdout

    damaged = _rcm("sessions", "inspect", "20250101-120000-broken", env=env)
    assert damaged.returncode == 2 and "recover" in damaged.stderr
    unknown = _rcm("sessions", "inspect", "../no-such-session", env=env)
    assert unknown.returncode == 2 and "no such file" in unknown.stderr
