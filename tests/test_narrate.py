"""`n2n data narrate` against a small OpenAI-compatible server on 127.0.0.1 (stdlib http.server)
that returns fixed text, fails some requests with 429/500 and records what it received."""
from __future__ import annotations

import base64
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from n2n.cli import main
from n2n.ingest import gnm
from n2n.narration.folder import FAILED, narrate_dataset, source_frame
from n2n.narration.overlay import Frame, dataset_camera, future_waypoints, horizon_frames, overlay_jpeg
from n2n.errors import UserError

pytest.importorskip("openai")

KEY = "sk-test-7f3a9c-never-on-disk"
REPLY = "A quiet corridor. One person ahead on the left, about 2 m away, walking away. Action: go straight."


def make_dataset(root: Path, lengths=(6, 5), fps=2.0) -> Path:
    for t, n in zip(("a", "b"), lengths):
        d = root / t
        d.mkdir(parents=True)
        for i in range(n):
            arr = np.full((24, 32, 3), 30 + 20 * i, np.uint8)
            Image.fromarray(arr).save(d / f"{i}.jpg", quality=95)
        pos = np.stack([0.4 * np.arange(n), 0.05 * np.arange(n) ** 2], 1)
        with open(d / gnm.TRAJ_DATA, "wb") as fh:
            import pickle
            pickle.dump({"position": pos, "yaw": np.zeros(n)}, fh)
    (root / "data_splits" / "train").mkdir(parents=True)
    (root / "data_splits" / "train" / "traj_names.txt").write_text("a\nb\n")
    cam = {"fx": 16.0, "fy": 16.0, "cx": 16.0, "cy": 12.0, "height_m": 0.5, "pitch_rad": 0.1}
    (root / "dataset.yaml").write_text(yaml.safe_dump({"fps": fps, "camera": cam}))
    return root


class Server:
    """Chat completions with a script: `fail_first` statuses for the first requests, and 500 for
    every request whose image is in `always_fail`."""

    def __init__(self, fail_first=(), always_fail=(), status_all=None, bodies_first=(), always_body=None):
        self.requests: list[dict] = []
        self.fail_first = list(fail_first)
        # 200s whose body is not a chat completion: (content type, bytes) for the first requests,
        # and {image url: (content type, bytes)} for every request with that image
        self.bodies_first, self.always_body = list(bodies_first), dict(always_body or {})
        self.always_fail = set(always_fail)
        self.status_all = status_all
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                req = json.loads(body)
                url = req["messages"][0]["content"][1]["image_url"]["url"]
                with outer.lock:
                    outer.requests.append({"path": self.path, "headers": {k.lower(): v for k, v in self.headers.items()}, "raw": body,
                                           "json": req, "image": url})
                    status = outer.status_all or (outer.fail_first.pop(0) if outer.fail_first else 200)
                    body = outer.bodies_first.pop(0) if outer.bodies_first else outer.always_body.get(url)
                if url in outer.always_fail:
                    status = 500
                ctype = "application/json"
                if body is not None:
                    ctype, payload = body
                elif status != 200:
                    payload = json.dumps({"error": {"message": f"scripted {status}"}}).encode()
                else:
                    payload = json.dumps({"id": "x", "object": "chat.completion", "created": 0,
                                          "model": req["model"], "choices": [{
                                              "index": 0, "finish_reason": "stop",
                                              "message": {"role": "assistant", "content": REPLY}}]}).encode()
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_port}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


def frame_of(root: Path, traj: str, i: int) -> Frame:
    from n2n.ingest.safe_pickle import load_traj_data
    d = load_traj_data(root / traj / gnm.TRAJ_DATA)
    wps = future_waypoints(d["position"], d["yaw"], i, horizon_frames(2.0))
    return Frame(traj, i, root / traj / f"{i}.jpg", wps, dataset_camera(root, root / traj, (24, 32)))


def data_url(root, traj, i) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(overlay_jpeg(frame_of(root, traj, i))).decode()


def params(server: Server, **kw):
    return {"base_url": server.url, "model": "test-vlm", "api_key_env": "N2N_TEST_VLM_KEY",
            "backoff": 0.01, "retries": 3, "timeout": 5.0, **kw}


def lines(root: Path) -> list[dict]:
    return [json.loads(s) for s in (root / gnm.NARRATIONS).read_text().splitlines()]


def test_overlay_requests_retries_failures_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("N2N_TEST_VLM_KEY", KEY)
    root = make_dataset(tmp_path / "ds")
    bad = data_url(root, "b", 2)
    with Server(fail_first=[429, 500], always_fail=[bad]) as srv:
        s = narrate_dataset(root, "openai", params(srv), concurrency=2, progress=False)
    assert s.requested == 11 and s.resumed == 0
    assert [(f["traj"], f["frame"], f["attempts"]) for f in s.failed] == [("b", 2, 4)]
    # 10 good frames, the 2 scripted failures retried, b/2 tried 1 + 3 times
    assert len(srv.requests) == 10 + 2 + 4
    expected = {data_url(root, t, i) for t, n in (("a", 6), ("b", 5)) for i in range(n)}
    assert {r["image"] for r in srv.requests} == expected       # each request carries its frame's overlay
    decoded = Image.open(__import__("io").BytesIO(base64.b64decode(bad.split(",", 1)[1])))
    plain = Image.open(root / "b" / "2.jpg")
    assert decoded.size[0] >= 480 and decoded.size[0] == plain.size[0] * 15    # upscaled for the VLM
    big_plain = np.asarray(plain.convert("RGB").resize(decoded.size, Image.NEAREST), float)
    red = np.asarray(decoded, float)
    assert (np.abs(red - big_plain).sum(2) > 100).mean() > 0.005            # the path is drawn on it
    for r in srv.requests:
        assert r["path"] == "/v1/chat/completions" and r["json"]["model"] == "test-vlm"
        assert "next 2.5 seconds" in r["json"]["messages"][0]["content"][0]["text"]
        assert r["headers"]["authorization"] == f"Bearer {KEY}"
        others = {k: v for k, v in r["headers"].items() if k != "authorization"}
        assert KEY not in json.dumps(others) and KEY.encode() not in r["raw"]
    got = lines(root)
    assert {(r["traj"], r["frame"]) for r in got} == {(t, i) for t, n in (("a", 6), ("b", 5)) for i in range(n)} - {("b", 2)}
    assert all(r["text"] == REPLY and r["narrator"].startswith("openai:test-vlm:") for r in got)
    assert json.loads((root / FAILED).read_text().splitlines()[0])["frame"] == 2
    assert gnm.read_narrations(root)["a"][0] == REPLY
    # a rerun sends only the missing frame, and then nothing is failed
    with Server() as srv2:
        s2 = narrate_dataset(root, "openai", params(srv2), concurrency=2, progress=False)
    assert [r["image"] for r in srv2.requests] == [bad] and s2.resumed == 10 and not s2.failed
    assert len(lines(root)) == 11 and not (root / FAILED).exists()
    # the key is in no file n2n wrote
    for p in root.rglob("*"):
        if p.is_file():
            assert KEY.encode() not in p.read_bytes(), p


def test_a_200_that_is_not_json_fails_that_sample_after_retries_with_the_key_redacted(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("N2N_TEST_VLM_KEY", KEY)
    root = make_dataset(tmp_path / "ds")
    page = f"<html><body>502 upstream: key {KEY} rejected by the gateway</body></html>".encode()
    bad = data_url(root, "b", 2)
    transient = [("application/json", b"{not json"), ("text/html", b"<html>busy</html>"),
                 ("application/json", b'{"error": "overloaded"}'), ("application/json", b"[1, 2]")]
    with Server(bodies_first=transient, always_body={bad: ("text/html", page)}) as srv:
        code = main(["data", "narrate", str(root), "--base-url", srv.url, "--model", "test-vlm",
                     "--api-key-env", "N2N_TEST_VLM_KEY", "--retries", "4", "--set", "backoff=0.01",
                     "--concurrency", "1", "--no-progress"])
    out = capsys.readouterr()
    assert code == 0 and "Traceback" not in out.err and KEY not in out.out + out.err   # as other failures
    assert len(srv.requests) == 11 + len(transient) + 4    # a/0 retried past the four transient replies; b/2 5 times
    failed = [json.loads(line) for line in (root / FAILED).read_text().splitlines()]
    assert [(f["traj"], f["frame"], f["attempts"]) for f in failed] == [("b", 2, 5)]
    error = failed[0]["error"]
    assert error.startswith("the server answered with a body that is not JSON: <html><body>502 upstream: key "
                            "[API key redacted] rejected")
    assert KEY not in (root / FAILED).read_text() and KEY not in (root / gnm.NARRATIONS).read_text()
    assert "11 frame(s) narrated now, 0 from earlier runs, 1 failed" in out.out and f"b frame 2: {error}" in out.out
    assert len(lines(root)) == 10


def test_server_text_is_redacted_before_it_is_cut(tmp_path, monkeypatch):
    from n2n.narration.vlm import OpenAINarrator

    monkeypatch.setenv("N2N_TEST_VLM_KEY", KEY)
    nar = OpenAINarrator(api_key_env="N2N_TEST_VLM_KEY")
    said = nar.relay("x" * 190 + KEY + "y" * 50)    # the key straddles the 200-character cut
    assert len(said) <= 200 and said.startswith("x" * 190 + "[API") and KEY[:3] not in said


def test_every_k_reuses_the_nearest_narration(tmp_path):
    root = make_dataset(tmp_path / "ds")
    with Server() as srv:
        narrate_dataset(root, "openai", params(srv), every=3, progress=False)
    assert len(srv.requests) == 4                    # a: 0, 3; b: 0, 3
    by = {(r["traj"], r["frame"]): r for r in lines(root)}
    assert len(by) == 11 and by[("a", 5)]["source_frame"] == 3 and by[("a", 1)]["source_frame"] == 0
    assert "source_frame" not in by[("a", 3)]
    assert [source_frame(f, 3, 6) for f in range(6)] == [0, 0, 3, 3, 3, 3]


def test_fatal_refusal_and_bad_options_exit_2(tmp_path, capsys):
    root = make_dataset(tmp_path / "ds")
    with Server(status_all=401) as srv:
        code = main(["data", "narrate", str(root), "--base-url", srv.url, "--model", "m", "--no-progress"])
    assert code == 2 and "401" in capsys.readouterr().err and len(srv.requests) < 11   # the run stops; it does not try every frame
    assert main(["data", "narrate", str(root), "--concurrency", "0", "--no-progress"]) == 2
    assert main(["data", "narrate", str(root), "--set", "colour=1", "--no-progress"]) == 2
    assert "takes no parameter 'colour'" in capsys.readouterr().err
    prompt = tmp_path / "p.txt"
    prompt.write_text("Describe $scene please")
    assert main(["data", "narrate", str(root), "--prompt", str(prompt), "--no-progress"]) == 2
    assert "unknown placeholder $scene" in capsys.readouterr().err
    assert main(["data", "narrate", str(root), "--narrator", "template", "--no-progress"]) == 2
    assert "only the embedded dataset" in capsys.readouterr().err


def test_custom_prompt_file_is_sent(tmp_path):
    root = make_dataset(tmp_path / "ds")
    prompt = tmp_path / "p.txt"
    prompt.write_text("Path ends at $final after $seconds s.")
    with Server() as srv:
        narrate_dataset(root, "openai", params(srv, prompt=str(prompt)), limit=1, progress=False)
    assert srv.requests[0]["json"]["messages"][0]["content"][0]["text"].startswith("Path ends at (")


def test_template_narrator_writes_what_the_generator_writes(tmp_path):
    from n2n.sim.synth import synthesize
    synthesize(tmp_path / "syn", episodes_per_scenario=1, image_size=(24, 32), max_seconds=6.0,
               progress=False, scenarios=["crowd"])
    root = tmp_path / "syn"
    original = {(r["traj"], r["frame"]): r for r in lines(root)}
    narrate_dataset(root, "template", {}, progress=False)
    again = {(r["traj"], r["frame"]): r for r in lines(root)}
    assert again.keys() == original.keys()
    assert all(again[k]["text"] == original[k]["text"] and again[k]["narrator"] == "template" for k in again)
    assert (root / "narrations.previous.jsonl").is_file()       # the old file is kept aside


def test_show_puts_the_narration_beside_the_overlay(tmp_path):
    from n2n.narration.commands import show_frame
    root = make_dataset(tmp_path / "ds")
    plain = show_frame(root, "a", 1, tmp_path / "plain.png")
    assert plain == ""
    (root / gnm.NARRATIONS).write_text(json.dumps({"traj": "a", "frame": 1, "text": REPLY}) + "\n")
    text = show_frame(root, "a", 1, tmp_path / "side.png")
    assert text == REPLY
    assert Image.open(tmp_path / "side.png").size[0] > Image.open(tmp_path / "plain.png").size[0]


def test_template_narrations_fit_clips_77_tokens():
    open_clip = pytest.importorskip("open_clip")
    from n2n.sim.template_narration import TEXT_TOKENS, narrate, token_estimate
    from n2n.sim.camera import CameraModel
    from n2n.sim.scenarios import make_episode
    from n2n.sim.recording import record_episode
    tok = open_clip.get_tokenizer("ViT-B-32")
    longest = 0
    for sc in ("crowd", "intersection"):
        rec, _ = record_episode(make_episode(sc, 2**24 + 7), CameraModel.default((24, 32)), max_time=8.0, min_frames=11)
        for t in range(rec.num_frames):
            text = narrate(rec, t)["text"]
            n = int((tok([text])[0] != 0).sum())          # start and end markers included
            assert n <= token_estimate(text) <= TEXT_TOKENS, text
            longest = max(longest, len(narrate(rec, t, max_tokens=None)["text"]))
    assert longest > 0
