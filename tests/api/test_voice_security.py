"""Security: tokens and scopes, Host allow-list, CORS, body/rate limits, bad input, the audit log, the banner."""

from __future__ import annotations

import json
import logging

import pytest
from fastapi.testclient import TestClient
from voice_kit import CONTROLLER, OPERATOR, TOKENS, VIEWER, alexa_body, auth, config, intent, make_cell

from cellctl.cell_link import LocalCellLink
from cellctl.config import ConfigError
from cellctl.voice_api.app import create_app
from cellctl.voice_api.security import TokenStore, parse_token_file, parse_token_spec


def test_authentication_and_scopes():
    cell = make_cell()
    client = cell.client
    missing = client.get("/v1/prompts")
    assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
    assert "missing bearer token" in missing.json()["detail"]
    assert client.get("/v1/prompts", headers=auth("not-a-real-token-000000")).status_code == 401
    assert client.get("/v1/prompts", headers={"Authorization": f"Basic {VIEWER}"}).status_code == 401
    assert client.get("/v1/prompts", headers=auth(VIEWER)).status_code == 200
    assert client.get("/v1/prompts", headers=auth(CONTROLLER)).status_code == 200  # controller implies viewer
    assert client.post("/v1/conversations", headers=auth(VIEWER)).status_code == 403
    assert client.post("/alexa", json=alexa_body(intent("CanGoIntent"), cell.clock)).status_code == 401
    assert (
        client.post("/alexa", json=alexa_body(intent("CanGoIntent"), cell.clock), headers=auth(VIEWER)).status_code
        == 403
    )
    assert not cell.link.voice_inputs and not cell.link.loop_commands


def test_healthz_and_docs_need_no_token():
    cell = make_cell()
    assert cell.client.get("/healthz").status_code == 200
    spec = cell.client.get("/openapi.json").json()
    assert "/alexa" in spec["paths"] and "/v1/prompts/{prompt_id}/answer" in spec["paths"]
    answer_schema = spec["components"]["schemas"]["AnswerIn"]
    assert answer_schema["examples"]  # request examples
    assert spec["paths"]["/alexa"]["post"]["requestBody"]["content"]["application/json"]["example"]["version"] == "1.0"
    assert cell.client.get("/docs").status_code == 200


def test_tokens_come_from_the_environment(tmp_path):
    file = tmp_path / "tokens"
    file.write_text(f"# cell tokens\n{CONTROLLER} controller\n")
    env = {"CELLCTL_TOKENS": f"{OPERATOR}=operator,viewer", "CELLCTL_TOKEN_FILE": str(file)}
    app = create_app(config(), LocalCellLink(), environ=env, start_poller=False)
    client = TestClient(app, base_url="http://127.0.0.1")
    assert client.post("/v1/conversations", headers=auth(OPERATOR)).status_code == 201
    assert client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).status_code == 201
    nobody = TestClient(
        create_app(config(), LocalCellLink(), environ={}, start_poller=False), base_url="http://127.0.0.1"
    )
    assert nobody.get("/v1/prompts", headers=auth(OPERATOR)).status_code == 401


@pytest.mark.parametrize(
    "tokens",
    [{"short": {"viewer"}}, {"a-long-enough-token-123": {"admin"}}, {"a-long-enough-token-123": set()},
     {"has spaces in it but long": {"viewer"}}],
)  # fmt: skip
def test_bad_token_definitions_are_config_errors(tokens):
    with pytest.raises(ConfigError, match="voice.tokens"):
        create_app(config(), LocalCellLink(), tokens=tokens)


def test_token_parsers():
    assert parse_token_spec("aaaaaaaaaaaaaaaa=viewer;bbbbbbbbbbbbbbbb=operator,controller") == {
        "aaaaaaaaaaaaaaaa": {"viewer"}, "bbbbbbbbbbbbbbbb": {"operator", "controller"}}  # fmt: skip
    assert parse_token_file("\n# c\ncccccccccccccccc viewer # x\n") == {"cccccccccccccccc": {"viewer"}}
    with pytest.raises(ValueError):
        parse_token_spec("nocolon")
    with pytest.raises(ValueError):
        parse_token_file("a b c")
    store = TokenStore({"dddddddddddddddd": {"operator"}})
    assert store.identify("dddddddddddddddd").scopes == frozenset({"operator", "viewer"})
    assert "dddd" not in repr(store.__dict__)  # only digests are kept


def test_host_allow_list():
    cell = make_cell()
    evil = TestClient(cell.app, base_url="http://rebind.attacker.example")
    response = evil.get("/v1/prompts", headers=auth(VIEWER))
    assert response.status_code == 400 and "allowed_hosts" in response.json()["detail"]
    assert evil.post("/v1/commands/stop", headers=auth(VIEWER)).status_code == 400
    assert not cell.link.loop_commands
    assert TestClient(cell.app, base_url="http://localhost:8080").get("/healthz").status_code == 200
    tunnel = make_cell(voice={"allowed_hosts": ["cell-7.example.org"]})
    assert TestClient(tunnel.app, base_url="https://CELL-7.example.org").get("/healthz").status_code == 200
    assert tunnel.client.get("/healthz").status_code == 200  # bind host 127.0.0.1 stays allowed


def test_no_cors_by_default_and_no_wildcard():
    cell = make_cell()
    preflight = cell.client.options("/v1/prompts", headers={"Origin": "http://evil.example",
                                                            "Access-Control-Request-Method": "GET"})  # fmt: skip
    assert "access-control-allow-origin" not in preflight.headers
    hmi = make_cell(voice={"cors_origins": ["http://hmi.local"]})
    ok = hmi.client.get("/v1/prompts", headers={**auth(VIEWER), "Origin": "http://hmi.local"})
    assert ok.headers["access-control-allow-origin"] == "http://hmi.local"
    other = hmi.client.get("/v1/prompts", headers={**auth(VIEWER), "Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in other.headers
    with pytest.raises(ConfigError, match="cors_origins"):
        create_app(config(cors_origins=["*"]), LocalCellLink(), tokens=TOKENS)


def test_body_size_limit():
    cell = make_cell(voice={"max_body_bytes": 2048})
    big = {"text": "x" * 4000}
    response = cell.client.post("/v1/commands", json=big, headers=auth(OPERATOR))
    assert response.status_code == 413

    def chunks():
        yield b'{"text": "'
        for _ in range(10):
            yield b"y" * 500
        yield b'"}'

    streamed = cell.client.post("/v1/commands", content=chunks(), headers={**auth(OPERATOR),
                                "Content-Type": "application/json"})  # fmt: skip
    assert streamed.status_code == 413
    assert cell.client.post("/alexa", content=b"{" * 5000, headers={**auth(OPERATOR),
                            "Content-Type": "application/json"}).status_code == 413  # fmt: skip
    assert not cell.link.voice_inputs and not cell.link.loop_commands


def test_rate_limit():
    cell = make_cell(voice={"rate_limit_per_s": 0.5, "rate_burst": 3})
    codes = [cell.client.get("/v1/prompts", headers=auth(VIEWER)).status_code for _ in range(5)]
    assert codes[:3] == [200, 200, 200] and codes[3:] == [429, 429]
    limited = cell.client.get("/v1/prompts", headers=auth(VIEWER))
    assert int(limited.headers["retry-after"]) >= 1
    assert cell.client.get("/v1/prompts", headers=auth(OPERATOR)).status_code == 200  # per client
    assert cell.client.get("/healthz").status_code == 200  # health checks are exempt


def test_json_content_type_is_required_for_bodies():
    cell = make_cell()
    response = cell.client.post("/v1/commands", content=b"text=stop", headers={
        **auth(OPERATOR), "Content-Type": "application/x-www-form-urlencoded"})  # fmt: skip
    assert response.status_code == 415
    assert not cell.link.loop_commands


BAD_BODIES = [
    b"{not json",
    b"[]",
    b'"text"',
    b'{"text": 5}',
    b'{"text": null}',
    b'{"text": ""}',
    b'{"text": "ok", "extra": 1}',
    b'{"answer": ["yes"]}',
    b'{"answer": "yes", "source": "telepathy"}',
    b'{"dialog": 3}',
    b'{"expires_s": "soon", "dialog": "MoveAway"}',
    b'{"expires_s": 1e9, "dialog": "MoveAway"}',
    b'{"answers": {"yes": "NOPE"}, "text": "x"}',
    b'{"gesture": "STOP", "confidence": "high"}',
    b'{"slots": {"area": 1}, "intent": "PlaceObjectIntent"}',
    b'{"channel": "has spaces"}',
    b'{"reason": 12}',
    b'{"text": "\\ud800"}',
]


def _post_endpoints(cell):
    cid = cell.client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    pid = cell.client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).json()["prompt"]["id"]
    return [
        ("/v1/conversations", OPERATOR), (f"/v1/conversations/{cid}/messages", OPERATOR), ("/v1/commands", OPERATOR),
        ("/v1/commands/resume", OPERATOR), ("/v1/prompts", CONTROLLER),
        (f"/v1/prompts/{pid}/answer", OPERATOR), (f"/v1/prompts/{pid}/cancel", CONTROLLER),
        ("/v1/gestures", OPERATOR), ("/alexa", OPERATOR),
    ]  # fmt: skip


def test_bad_input_is_4xx_with_a_message_and_changes_nothing():
    cell = make_cell()
    endpoints = _post_endpoints(cell)
    before = (len(cell.link.voice_inputs), len(cell.link.loop_commands), len(cell.link.gesture_events),
              len(cell.service.manager.list_prompts()), len(cell.service.manager.list_conversations()),
              len(cell.service.audit.recent(1000)))  # fmt: skip
    for path, token in endpoints:
        for raw in BAD_BODIES:
            response = cell.client.post(path, content=raw, headers={**auth(token), "Content-Type": "application/json"})
            assert 400 <= response.status_code < 500, (path, raw, response.status_code, response.text)
            assert response.json()["detail"], (path, raw)
    after = (len(cell.link.voice_inputs), len(cell.link.loop_commands), len(cell.link.gesture_events),
             len(cell.service.manager.list_prompts()), len(cell.service.manager.list_conversations()),
             len(cell.service.audit.recent(1000)))  # fmt: skip
    assert after == before


def test_a_malformed_body_never_blocks_a_stop_or_pause():
    cell = make_cell()
    for raw in BAD_BODIES:
        for kind in ("stop", "pause"):
            response = cell.client.post(f"/v1/commands/{kind}", content=raw,
                                        headers={**auth(VIEWER), "Content-Type": "application/json"})  # fmt: skip
            assert response.status_code == 200, (raw, response.text)
    assert [c.kind for c in cell.link.loop_commands] == ["stop", "pause"] * len(BAD_BODIES)
    ok = cell.client.post("/v1/commands/stop", json={"reason": "red button"}, headers=auth(VIEWER)).json()
    assert "note" not in ok and cell.link.loop_commands[-1].detail == "red button"


@pytest.mark.parametrize("path", ["/v1/prompts/%00", "/v1/conversations/" + "x" * 5000, "/v1/nothing-here"])
def test_odd_paths_are_4xx(path):
    cell = make_cell()
    response = cell.client.get(path, headers=auth(VIEWER))
    assert 400 <= response.status_code < 500 and response.json()["detail"]


def test_wrong_query_types_are_422():
    cell = make_cell()
    assert cell.client.get("/v1/events", params={"after": "yesterday"}, headers=auth(VIEWER)).status_code == 422
    assert cell.client.get("/v1/fused", params={"limit": 100000}, headers=auth(VIEWER)).status_code == 422
    assert cell.client.delete("/v1/prompts", headers=auth(VIEWER)).status_code == 405


def test_audit_log_is_append_only_json_lines(tmp_path):
    path = tmp_path / "audit" / "voice.jsonl"
    cell = make_cell(audit_log_path=str(path))
    client = cell.client
    cid = client.post("/v1/conversations", headers=auth(OPERATOR)).json()["conversation_id"]
    client.post(f"/v1/conversations/{cid}/messages", json={"text": "put it on the left"}, headers=auth(OPERATOR))
    prompt = client.post("/v1/prompts", json={"dialog": "MoveAway"}, headers=auth(CONTROLLER)).json()["prompt"]
    client.post(f"/v1/prompts/{prompt['id']}/answer", json={"answer": "yes"}, headers=auth(OPERATOR))
    client.post("/v1/commands/stop", headers=auth(VIEWER))
    lines_before_reads = path.read_text().splitlines()
    client.get("/v1/prompts", headers=auth(VIEWER))
    client.get(f"/v1/conversations/{cid}/events", headers=auth(VIEWER))
    lines = path.read_text().splitlines()
    assert lines == lines_before_reads  # reads change nothing, log nothing
    entries = [json.loads(line) for line in lines]
    actions = [e["action"] for e in entries]
    assert actions == ["conversation.create", "voice.input", "prompt.create", "prompt.answer", "loop.stop"]
    answer = entries[3]
    assert answer["prompt_id"] == prompt["id"] and answer["answer"] == "yes" and answer["loop"] == ["answer", "recheck"]
    assert answer["request"] == f"POST /v1/prompts/{prompt['id']}/answer" and answer["identity"].startswith("tok-")
    text = path.read_text()
    assert OPERATOR not in text and VIEWER not in text and CONTROLLER not in text
    cell2 = make_cell(audit_log_path=str(path))
    cell2.client.post("/v1/commands/pause", headers=auth(VIEWER))
    assert path.read_text().startswith(text)  # appended, never rewritten


def test_local_mode_says_so_loudly(caplog):
    with caplog.at_level(logging.WARNING, logger="cellctl.voice_api"):
        cell = make_cell()
        with cell.client:
            pass
    assert "LOCAL MODE" in caplog.text and "NOT checked" in caplog.text
