"""A small in-memory, Hugging Face Hub-compatible HTTP server for tests (stdlib only).

It implements what `huggingface_hub` needs to create a model repo, commit files to it (regular, non-LFS
uploads: set `HF_HUB_DISABLE_XET=1`), and to read revisions back: repo create, README metadata
validation, preupload, commit, revision info, tree listing and file resolve (HEAD and GET). Every
commit gets a new 40-hex sha, so revision pinning behaves as on the real Hub.

Use in-process (`with HubServer() as hub: hub.url`) or as a script (`python tests/hub_server.py`), which
prints the URL on its first line and serves until killed. Point `HF_ENDPOINT` at the URL *before*
`huggingface_hub` is imported (it reads its constants at import time), e.g. in a subprocess.
"""

from __future__ import annotations

import base64
import hashlib
import json
import sys
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, unquote, urlparse


def git_blob_sha(content: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(content) + content).hexdigest()


@dataclass
class Repo:
    commits: dict[str, dict[str, bytes]] = field(default_factory=dict)
    refs: dict[str, str] = field(default_factory=dict)

    def commit(self, files: dict[str, bytes], message: str) -> str:
        parent = self.refs.get("main", "")
        digest = hashlib.sha1(f"{parent}\n{message}\n{len(self.commits)}".encode())
        for path in sorted(files):
            digest.update(path.encode() + b"\0" + git_blob_sha(files[path]).encode())
        sha = digest.hexdigest()
        self.commits[sha] = dict(files)
        self.refs["main"] = sha
        return sha

    def resolve(self, revision: str) -> str | None:
        revision = unquote(revision)
        if revision in self.refs:
            return self.refs[revision]
        return revision if revision in self.commits else None


class HubState:
    def __init__(self) -> None:
        self.repos: dict[str, Repo] = {}
        self.lock = threading.Lock()


class Handler(BaseHTTPRequestHandler):
    state: HubState
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - BaseHTTPRequestHandler's name
        pass

    # --------------------------------------------------------------------- helpers

    def _send(self, status: int, body: bytes = b"", headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, payload: object, headers: dict[str, str] | None = None) -> None:
        self._send(
            status, json.dumps(payload).encode(), {"Content-Type": "application/json", **(headers or {})}
        )

    def _error(self, status: int, code: str, message: str) -> None:
        self._json(status, {"error": message}, {"X-Error-Code": code, "X-Error-Message": message})

    def _body(self) -> bytes:
        length = int(self.headers.get("Content-Length") or 0)
        return self.rfile.read(length) if length else b""

    def _repo_and_revision(self, repo_id: str, revision: str) -> tuple[Repo, str] | None:
        repo = self.state.repos.get(repo_id)
        if repo is None:
            self._error(404, "RepoNotFound", f"Repository {repo_id} not found")
            return None
        sha = repo.resolve(revision)
        if sha is None:
            self._error(404, "RevisionNotFound", f"Invalid rev id: {revision}")
            return None
        return repo, sha

    # --------------------------------------------------------------------- routing

    def do_HEAD(self) -> None:  # noqa: N802 - http.server's naming
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802
        url = urlparse(self.path)
        parts = [unquote(p) for p in url.path.strip("/").split("/")]
        query = parse_qs(url.query)
        with self.state.lock:
            if parts[:2] == ["api", "models"] and len(parts) >= 4:
                repo_id = "/".join(parts[2:4])
                rest = parts[4:]
                if not rest:
                    return self._info(repo_id, "main")
                if rest[0] == "revision" and len(rest) == 2:
                    return self._info(repo_id, rest[1])
                if rest[0] == "tree" and len(rest) >= 2:
                    recursive = query.get("recursive", ["false"])[0].lower() in ("1", "true")
                    return self._tree(repo_id, rest[1], "/".join(rest[2:]), recursive)
            if len(parts) >= 5 and parts[2] == "resolve":
                return self._resolve("/".join(parts[:2]), parts[3], "/".join(parts[4:]))
        self._error(404, "EntryNotFound", f"no route for GET {url.path}")

    def do_POST(self) -> None:  # noqa: N802
        url = urlparse(self.path)
        parts = [unquote(p) for p in url.path.strip("/").split("/")]
        body = self._body()
        with self.state.lock:
            if parts == ["api", "repos", "create"]:
                return self._create(json.loads(body or b"{}"))
            if parts == ["api", "validate-yaml"]:
                return self._validate_yaml(json.loads(body or b"{}"))
            if parts[:2] == ["api", "models"] and len(parts) == 6 and parts[4] in ("preupload", "commit"):
                repo_id = "/".join(parts[2:4])
                if parts[4] == "preupload":
                    return self._preupload(repo_id, parts[5], json.loads(body or b"{}"))
                return self._commit(repo_id, parts[5], body)
        self._error(404, "EntryNotFound", f"no route for POST {url.path}")

    # --------------------------------------------------------------------- endpoints

    def _base_url(self) -> str:
        host, port = self.server.server_address[:2]
        return f"http://{host}:{port}"

    def _create(self, payload: dict) -> None:
        if payload.get("type", "model") not in (None, "model"):
            return self._error(400, "BadRequest", "this test server only hosts model repos")
        name, organization = payload.get("name"), payload.get("organization")
        repo_id = f"{organization}/{name}" if organization else f"user/{name}"
        if repo_id in self.state.repos:
            return self._json(409, {"error": "You already created this model repo", "url": f"/{repo_id}"})
        repo = Repo()
        repo.commit(
            {".gitattributes": b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n"}, "initial commit"
        )
        self.state.repos[repo_id] = repo
        self._json(200, {"url": f"{self._base_url()}/{repo_id}", "name": repo_id})

    def _validate_yaml(self, payload: dict) -> None:
        # Only the README's front-matter framing is checked (no YAML parser in the stdlib).
        content = str(payload.get("content", ""))
        if content.startswith("---") and "\n---" not in content[3:]:
            return self._json(400, {"errors": [{"message": "unterminated YAML front matter"}]})
        self._json(200, {"errors": [], "warnings": []})

    def _info(self, repo_id: str, revision: str) -> None:
        found = self._repo_and_revision(repo_id, revision)
        if found is None:
            return
        repo, sha = found
        files = repo.commits[sha]
        self._json(
            200,
            {
                "id": repo_id,
                "modelId": repo_id,
                "sha": sha,
                "private": False,
                "siblings": [{"rfilename": path} for path in sorted(files)],
            },
        )

    def _tree(self, repo_id: str, revision: str, prefix: str, recursive: bool) -> None:
        found = self._repo_and_revision(repo_id, revision)
        if found is None:
            return
        repo, sha = found
        prefix = prefix.strip("/")
        base = f"{prefix}/" if prefix else ""
        entries: dict[str, dict] = {}
        for path, content in sorted(repo.commits[sha].items()):
            if not path.startswith(base):
                continue
            relative = path[len(base) :].split("/")
            # Folders on the way to the file are listed as well (all of them when recursive).
            depth = len(relative) - 1 if recursive else min(1, len(relative) - 1)
            for i in range(1, depth + 1):
                folder = base + "/".join(relative[:i])
                entries.setdefault(
                    folder, {"type": "directory", "oid": git_blob_sha(folder.encode()), "path": folder}
                )
            if recursive or len(relative) == 1:
                entries[path] = {
                    "type": "file",
                    "oid": git_blob_sha(content),
                    "size": len(content),
                    "path": path,
                }
        if prefix and not entries:
            return self._error(404, "EntryNotFound", f"{prefix} does not exist at {revision}")
        self._json(200, list(entries.values()))

    def _resolve(self, repo_id: str, revision: str, path: str) -> None:
        found = self._repo_and_revision(repo_id, revision)
        if found is None:
            return
        repo, sha = found
        content = repo.commits[sha].get(path)
        if content is None:
            return self._error(404, "EntryNotFound", f"{path} does not exist at {revision}")
        etag = f'"{git_blob_sha(content)}"'
        self._send(
            200,
            content,
            {"X-Repo-Commit": sha, "ETag": etag, "Content-Type": "application/octet-stream"},
        )

    def _preupload(self, repo_id: str, revision: str, payload: dict) -> None:
        if self._repo_and_revision(repo_id, revision) is None:
            return
        files = [
            {"path": f["path"], "uploadMode": "regular", "shouldIgnore": False, "oid": None}
            for f in payload.get("files", [])
        ]
        self._json(200, {"files": files, "commitOid": self.state.repos[repo_id].resolve(revision)})

    def _commit(self, repo_id: str, revision: str, body: bytes) -> None:
        found = self._repo_and_revision(repo_id, revision)
        if found is None:
            return
        repo, sha = found
        files = dict(repo.commits[sha])
        message = ""
        for line in body.splitlines():
            if not line.strip():
                continue
            item = json.loads(line)
            key, value = item.get("key"), item.get("value", {})
            if key == "header":
                message = value.get("summary", "")
            elif key == "file":
                if value.get("encoding", "base64") != "base64":
                    return self._error(400, "BadRequest", f"unsupported encoding {value.get('encoding')}")
                files[value["path"]] = base64.b64decode(value["content"])
            elif key == "deletedFile":
                files.pop(value["path"], None)
            elif key == "deletedFolder":
                folder = value["path"].rstrip("/") + "/"
                files = {p: c for p, c in files.items() if not p.startswith(folder)}
            else:
                return self._error(400, "BadRequest", f"unsupported commit operation {key!r} (no LFS here)")
        new_sha = repo.commit(files, message)
        self._json(
            200,
            {
                "commitUrl": f"{self._base_url()}/{repo_id}/commit/{new_sha}",
                "commitOid": new_sha,
                "pullRequestUrl": None,
            },
        )


class HubServer:
    """Run the server on 127.0.0.1 in a background thread: `with HubServer() as hub: ... hub.url`."""

    def __init__(self, port: int = 0) -> None:
        self.state = HubState()
        handler = type("BoundHandler", (Handler,), {"state": self.state})
        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> HubServer:
        self.thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> HubServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    server = HubServer(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    print(server.url, flush=True)
    try:
        server.httpd.serve_forever()
    except KeyboardInterrupt:
        pass
