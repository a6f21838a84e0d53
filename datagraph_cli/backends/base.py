"""The backend contract: what the query engine asks of a backend, declared once.

``Backend`` is all a backend must be: a name, a model and a prompt version (the answer cache keys on
them, with the node's content and the question) and ``answer(snapshot, question)``, called from
several threads at once, so it must be thread-safe.

``PreparingBackend`` adds the optional hooks of a backend whose request has a question-independent
part, its payload (``Prepared``: a geometry summary and PNG views; CPU work), that is worth making
ahead of the model call. The query engine checks ``isinstance(backend, PreparingBackend)`` and then
makes payloads on its own prepare threads while other threads wait on the model; the ask half keeps
payloads in the store's cache under ``payload_key`` and may have them made by worker processes.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from datagraph_cli.backends.payload import Prepared
from datagraph_cli.types import Answer, NodeSnapshot

__all__ = ["Backend", "PreparingBackend", "Prepared"]


@runtime_checkable
class Backend(Protocol):
    """Answers one question about one node (place). ``answer`` is called from several threads at once."""

    name: str
    model: str
    prompt_version: str

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer: ...

    # Optional: ``answer_content(snapshot) -> str``, what the answer cache keys the node's data by when
    # the backend reads more than its cloud (the openai backend: the camera keyframes it sends);
    # without it, the PLY's ``content_hash``.


@runtime_checkable
class PreparingBackend(Backend, Protocol):
    """A backend whose requests carry a payload that can be made ahead of the call and cached.

    image_size:            px of each view in the payload.
    payload_key(snapshot): the payload's cache key (it must change whenever the payload would), or
                           None when this payload must not be cached (no content hash; custom
                           describe or render functions whose output nothing ties to the content).
    prepare(snapshot):     make the payload (CPU only, no network).
    answer(snapshot, question, prepared): ask with a payload from ``prepare`` (or from the cache);
                           None makes it during the call.
    """

    image_size: int

    def payload_key(self, snapshot: NodeSnapshot) -> str | None: ...

    def prepare(self, snapshot: NodeSnapshot) -> Prepared: ...

    def answer(self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None) -> Answer: ...
