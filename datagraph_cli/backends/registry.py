"""Choosing a backend: the registry of backends by name and the settings read from the environment.

Two backends are registered:

* ``builtin`` - ``backends.builtin.BuiltinBackend``: answers from measured geometry, offline.
* ``openai``  - ``backends.openai.OpenAIBackend``: any OpenAI-compatible ``/chat/completions``
  endpoint (Ollama, vLLM, llama.cpp server, LM Studio, a cloud API).

Nothing leaves the machine unless the user configured an endpoint (``--lmm-url`` or
``DATAGRAPH_LMM_URL``); see :func:`resolve_backend_settings`. A backend's module (and what it
imports: the geometry layer, httpx) is imported when that backend is made.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from datagraph_cli.backends.base import Backend
from datagraph_cli.errors import InputError

# The builtin analyst's own options; anything else (the openai backend's timeout, retries, image
# size) is meant for an LMM and ignored.
_BUILTIN_OPTIONS = ("robot_width", "robot_height")


def _builtin(*, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any) -> Backend:
    from datagraph_cli.backends.builtin import BuiltinBackend

    # The builtin backend is offline: url, api_key and the LMM model name (often set in the
    # environment for the openai backend) are ignored.
    return BuiltinBackend(**{k: v for k, v in opts.items() if k in _BUILTIN_OPTIONS})


def _openai(*, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any) -> Backend:
    from datagraph_cli.backends.openai import OpenAIBackend

    if not url:
        raise InputError(
            "the openai backend needs an endpoint: give `url` or set DATAGRAPH_LMM_URL "
            "(e.g. http://127.0.0.1:11434/v1 for Ollama)",
            param="url",
        )
    return OpenAIBackend(url, model or "", api_key=api_key, **opts)


BACKENDS: dict[str, Callable[..., Backend]] = {"builtin": _builtin, "openai": _openai}


def make_backend(
    name: str, *, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any
) -> Backend:
    """Build a backend by registry name ("builtin" or "openai"); opts go to its constructor."""
    key = (name or "").strip().lower()
    factory = BACKENDS.get(key)
    if factory is None:
        raise InputError(f"unknown LMM backend {name!r}: choose one of {', '.join(sorted(BACKENDS))}", param="backend")
    return factory(url=url, model=model, api_key=api_key, **opts)


@dataclass(frozen=True)
class BackendSettings:
    """Resolved backend choice. ``api_key`` is hidden from repr."""

    name: str
    url: str | None
    model: str | None
    api_key: str | None = None

    def __repr__(self) -> str:
        key = "set" if self.api_key else "none"
        return f"BackendSettings(name={self.name!r}, url={self.url!r}, model={self.model!r}, api_key={key})"

    __str__ = __repr__


def _env(env: Mapping[str, str], name: str) -> str | None:
    value = env.get(name, "")
    return value.strip() or None


def resolve_backend_settings(
    lmm: str | None, url: str | None, model: str | None, env: Mapping[str, str] = os.environ
) -> BackendSettings:
    """Apply the environment to the CLI's --lmm / --lmm-url / --model (options win over env vars).

    DATAGRAPH_LMM picks the backend, DATAGRAPH_LMM_URL the endpoint, DATAGRAPH_MODEL the model,
    DATAGRAPH_API_KEY the key. The default backend is ``builtin`` unless an endpoint URL is
    configured, in which case it is ``openai``. OPENAI_API_KEY is the fallback key, as in the openai
    SDK; either key is sent only to the endpoint the user configured.
    """
    url = (url or "").strip() or _env(env, "DATAGRAPH_LMM_URL")
    model = (model or "").strip() or _env(env, "DATAGRAPH_MODEL")
    name = ((lmm or "").strip() or _env(env, "DATAGRAPH_LMM") or ("openai" if url else "builtin")).lower()
    if name not in BACKENDS:
        raise InputError(
            f"unknown LMM backend {name!r} (given or DATAGRAPH_LMM): choose one of {', '.join(sorted(BACKENDS))}",
            param="backend",
        )
    if name == "builtin":
        return BackendSettings("builtin", None, None, None)  # DATAGRAPH_MODEL names an LMM, not the analyst
    if not url:
        raise InputError(
            "the openai backend needs an endpoint: give `url` or set DATAGRAPH_LMM_URL "
            "(e.g. http://127.0.0.1:11434/v1 for Ollama)",
            param="url",
        )
    from datagraph_cli.backends.openai import chat_completions_url

    chat_completions_url(url)  # validates early, with a clear message
    if not model:
        raise InputError(
            "the openai backend needs a model: give `model` or set DATAGRAPH_MODEL (e.g. qwen2.5vl:7b)", param="model"
        )
    # The key goes only to the endpoint the user configured (never anywhere by default).
    key = _env(env, "DATAGRAPH_API_KEY") or _env(env, "OPENAI_API_KEY")
    return BackendSettings("openai", url, model, key)
