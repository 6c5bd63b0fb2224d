"""Browser-origin defences (app/api/security.py): foreign Host names get 400, foreign Origins 403,
before anything is leased or stored; the page cannot be framed and its content type not sniffed."""

import pytest

from app.api.security import CONTENT_SECURITY_POLICY, host_name

LABEL = {"annotator": "alice", "preference": "left"}


@pytest.mark.parametrize("host", ["127.0.0.1:8000", "localhost", "LOCALHOST:1", "[::1]:8000"])
def test_loopback_host_names_are_answered(client, host):
    response = client.get("/api/health", headers={"Host": host})
    assert response.status_code == 200 and response.json()["status"] == "ok"


def test_a_foreign_host_is_refused_and_nothing_is_stored(client, seed, store):
    """DNS rebinding: the attacker's name resolves to 127.0.0.1, so it arrives as the Host."""
    _, (pair_id,) = seed(1)
    for request in (lambda h: client.get("/api/pairs/next", params={"annotator": "alice"}, headers=h),
                    lambda h: client.post("/api/labels", json={"pair_id": pair_id, **LABEL}, headers=h)):
        response = request({"Host": "rebind.evil.example"})
        assert response.status_code == 400
        assert "rebind.evil.example" in response.json()["detail"] and "DIPPER_ALLOWED_HOSTS" in response.json()["detail"]
    assert store.label_records() == []
    # the pair was not leased to alice by the refused GET: bob gets it
    assert client.get("/api/pairs/next", params={"annotator": "bob"}).json()["pair_id"] == pair_id


def test_a_foreign_origin_is_refused_and_the_own_origin_passes(client, seed, store):
    _, (pair_id,) = seed(1)
    foreign = {"Origin": "https://evil.example"}
    assert client.get("/api/pairs/next", params={"annotator": "alice"}, headers=foreign).status_code == 403
    refused = client.post("/api/labels", json={"pair_id": pair_id, **LABEL}, headers=foreign)
    assert refused.status_code == 403 and "evil.example" in refused.json()["detail"]
    for origin in ("null", "http://127.0.0.1:9999", "http://localhost"):  # another port or name is another site
        assert client.post("/api/labels", json={"pair_id": pair_id, **LABEL},
                           headers={"Origin": origin}).status_code == 403
    assert store.label_records() == []
    own = client.post("/api/labels", json={"pair_id": pair_id, **LABEL}, headers={"Origin": "http://127.0.0.1"})
    assert own.status_code == 201
    assert [r.annotator for r in store.label_records()] == ["alice"]


def test_allowed_hosts_extend_the_loopback_names(settings, clock):
    import dataclasses

    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(dataclasses.replace(settings, allowed_hosts=("labels.example.org",)), clock=clock)
    with TestClient(app, base_url="http://labels.example.org") as client:
        assert client.get("/api/health").status_code == 200
        assert client.get("/api/health", headers={"Host": "other.example.org"}).status_code == 400


def test_allowed_hosts_come_from_the_environment(tmp_path):
    from app.settings import Settings, SettingsError

    settings = Settings.from_env(tmp_path, {"DIPPER_ALLOWED_HOSTS": " labels.example.org , 192.168.1.20 "})
    assert settings.allowed_hosts == ("labels.example.org", "192.168.1.20")
    with pytest.raises(SettingsError, match="bare host names"):
        Settings.from_env(tmp_path, {"DIPPER_ALLOWED_HOSTS": "http://labels.example.org/"})


def test_an_oversized_request_head_is_refused_and_nothing_is_stored(client, seed, store):
    from app.api.security import MAX_HEADER_BYTES

    _, (pair_id,) = seed(1)
    body = {"pair_id": pair_id, "annotator": "ann", "preference": "left"}
    big = client.post("/api/labels", json=body, headers={"X-Padding": "a" * MAX_HEADER_BYTES})
    assert big.status_code == 431 and "over this server's" in big.json()["detail"]
    assert store.label_records() == []
    assert client.post("/api/labels", json=body, headers={"X-Padding": "a" * 1000}).status_code == 201


def test_security_headers(client):
    page = client.get("/")
    assert page.status_code == 200
    assert page.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
    assert "frame-ancestors 'none'" in page.headers["content-security-policy"]
    assert page.headers["x-frame-options"] == "DENY"
    api = client.get("/api/health")
    assert api.headers["x-content-type-options"] == "nosniff"
    docs = client.get("/docs")  # Swagger UI's page runs inline script: no CSP there, the rest stays
    assert docs.status_code == 200 and "content-security-policy" not in docs.headers
    assert docs.headers["x-frame-options"] == "DENY"


@pytest.mark.parametrize("header, name", [("127.0.0.1:8000", "127.0.0.1"), ("[::1]:80", "::1"), ("::1", "::1"),
                                          ("Example.ORG", "example.org"), ("[::1", "::1")])
def test_host_name(header, name):
    assert host_name(header) == name
