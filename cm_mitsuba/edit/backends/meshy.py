"""Meshy's hosted image-to-3D service as a lifter (the generator the CraftMesh paper used).

The client follows Meshy's documented REST protocol, with the standard library only:

1. ``POST {base_url}/openapi/v1/image-to-3d`` with ``Authorization: Bearer <key>`` and JSON
   ``{"image_url": "data:image/png;base64,...", "enable_pbr": true, ...}`` answers
   ``{"result": "<task id>"}``;
2. ``GET {base_url}/openapi/v1/image-to-3d/<task id>`` answers ``{"id", "status", "progress",
   "model_urls": {"glb": url, ...}, "task_error": {"message": ...}}``, ``status`` being
   ``PENDING``, ``IN_PROGRESS``, ``SUCCEEDED``, ``FAILED`` or ``CANCELED``; it is polled until
   the task ends or ``timeout`` passes;
3. the GLB at ``model_urls["glb"]`` is downloaded and loaded.

The key is sent to ``base_url``'s host only, never to the (pre-signed) model URL.  The
package's tests run this client against a local HTTP server that speaks this protocol;
they never contact Meshy.
"""
from __future__ import annotations

import base64
import json
import os
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np

from ...io.files import InputError, load_mesh, write_image
from ...mesh.objects import TexturedMesh
from ...spec import EditSpec, SpecError
from .base import BackendError, check_options, check_reference_image

DEFAULT_BASE_URL = "https://api.meshy.ai"
ENDPOINT = "/openapi/v1/image-to-3d"
ENDED = ("SUCCEEDED", "FAILED", "CANCELED")
REQUEST_TIMEOUT = 60.0  # seconds for any single HTTP exchange


class MeshyLifter:
    """Lift the edited image with Meshy's image-to-3D API.

    ================  =====================================================================
    ``api_key``       Meshy API key (default: ``$MESHY_API_KEY``).
    ``base_url``      service root (default ``https://api.meshy.ai``).
    ``poll_interval`` seconds between status requests (default 5).
    ``timeout``       seconds to wait for the task in all (default 900).
    ``enable_pbr``    ask for PBR maps (default true).
    ``request``       further documented request fields, e.g. ``{"ai_model": "meshy-5"}``.
    ================  =====================================================================
    """

    name = "meshy"
    OPTIONS = {"api_key": "Meshy API key (default $MESHY_API_KEY)", "base_url": f"default {DEFAULT_BASE_URL}",
               "poll_interval": "seconds between polls (default 5)", "timeout": "seconds in all (default 900)",
               "enable_pbr": "ask for PBR maps (default true)",
               "request": "extra JSON fields for the image-to-3d request"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        self.base_url = str(self.options.get("base_url", DEFAULT_BASE_URL)).rstrip("/")
        if urllib.parse.urlsplit(self.base_url).scheme not in ("http", "https"):
            raise SpecError(f"base_url must be an http(s) URL, got {self.base_url!r}")
        try:
            self.poll_interval = float(self.options.get("poll_interval", 5.0))
            self.timeout = float(self.options.get("timeout", 900.0))
        except (TypeError, ValueError):
            raise SpecError("poll_interval and timeout must be numbers of seconds") from None
        if self.poll_interval < 0 or self.timeout <= 0:
            raise SpecError("poll_interval must be >= 0 and timeout > 0 seconds")
        self.extra = self.options.get("request", {})
        if not isinstance(self.extra, dict):
            raise SpecError('the "request" option must be a JSON object of Meshy request fields')

    def _key(self) -> str:
        key = self.options.get("api_key") or os.environ.get("MESHY_API_KEY", "")
        if not key:
            raise BackendError("no Meshy API key: set MESHY_API_KEY or the lifter option \"api_key\"")
        return str(key)

    # ------------------------------------------------------------------------------------
    # HTTP
    # ------------------------------------------------------------------------------------

    def _open(self, url: str, key: str | None, body: dict | None = None) -> bytes:
        """The response body of a GET (or a JSON POST when ``body`` is given); HTTP and
        network failures become one-line :class:`BackendError` messages."""
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        if key is not None:
            headers["Authorization"] = f"Bearer {key}"
        request = urllib.request.Request(url, data=data, headers=headers, method="POST" if data else "GET")
        try:
            with urllib.request.urlopen(request, timeout=REQUEST_TIMEOUT) as response:
                return response.read()
        except urllib.error.HTTPError as exc:
            hint = " (check the API key)" if exc.code in (401, 403) else ""
            raise BackendError(f"Meshy {request.method} {url} failed with HTTP {exc.code}: "
                               f"{_error_message(exc)}{hint}") from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise BackendError(f"cannot reach Meshy at {url}: {reason}") from None

    def _json(self, url: str, key: str, body: dict | None = None) -> dict:
        raw = self._open(url, key, body)
        try:
            data = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise BackendError(f"Meshy answered {url} with something that is not JSON: {raw[:80]!r}") from None
        if not isinstance(data, dict):
            raise BackendError(f"Meshy answered {url} with {type(data).__name__}, not a JSON object")
        return data

    # ------------------------------------------------------------------------------------
    # The task
    # ------------------------------------------------------------------------------------

    def submit(self, image: np.ndarray, key: str) -> str:
        """Create an image-to-3D task for ``image``; returns its id."""
        with tempfile.TemporaryDirectory(prefix="cm_meshy_") as tmp:
            png = write_image(Path(tmp) / "edited.png", image).read_bytes()
        body = {"image_url": "data:image/png;base64," + base64.b64encode(png).decode(),
                "enable_pbr": bool(self.options.get("enable_pbr", True)), **self.extra}
        task = self._json(self.base_url + ENDPOINT, key, body).get("result")
        if not isinstance(task, str) or not task:
            raise BackendError("Meshy accepted the request but returned no task id (\"result\")")
        return task

    def wait(self, task: str, key: str) -> dict:
        """Poll the task until it ends; the final status object of a SUCCEEDED task."""
        url = f"{self.base_url}{ENDPOINT}/{urllib.parse.quote(task, safe='')}"
        deadline = time.monotonic() + self.timeout
        while True:
            status = self._json(url, key)
            state = status.get("status")
            if state == "SUCCEEDED":
                return status
            if state in ENDED:
                message = (status.get("task_error") or {}).get("message") or "no message"
                raise BackendError(f"Meshy task {task} {state}: {message}")
            if time.monotonic() + self.poll_interval > deadline:
                raise BackendError(f"Meshy task {task} did not finish within {self.timeout:g} s (status {state}, "
                                   f"progress {status.get('progress', '?')}%); raise the \"timeout\" option")
            time.sleep(self.poll_interval)

    def download(self, status: dict) -> TexturedMesh:
        """The GLB of a finished task, loaded."""
        url = (status.get("model_urls") or {}).get("glb")
        if not url:
            raise BackendError(f"Meshy task {status.get('id', '?')} SUCCEEDED without a GLB in model_urls")
        # Pre-signed asset URLs live on other hosts: the key goes to the API host only.
        same_host = urllib.parse.urlsplit(url).netloc == urllib.parse.urlsplit(self.base_url).netloc
        data = self._open(url, self._key() if same_host else None)
        with tempfile.TemporaryDirectory(prefix="cm_meshy_") as tmp:
            path = Path(tmp) / "model.glb"
            path.write_bytes(data)
            try:
                return load_mesh(path)
            except InputError as exc:
                raise BackendError(f"Meshy's GLB cannot be used: {exc}") from None

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        img = check_reference_image(image, spec)
        key = self._key()
        return self.download(self.wait(self.submit(img, key), key))

    def __repr__(self) -> str:
        return (f"MeshyLifter(base_url={self.base_url!r}, timeout={self.timeout:g}, "
                f"poll_interval={self.poll_interval:g})")


def _error_message(exc: urllib.error.HTTPError) -> str:
    """The service's own error text (JSON ``message``) or the HTTP reason."""
    try:
        body = exc.read().decode(errors="replace")
    except OSError:
        body = ""
    try:
        message = json.loads(body).get("message")
    except (json.JSONDecodeError, AttributeError):
        message = None
    return str(message or body.strip()[:200] or exc.reason)
