"""Labelling in the 3-D view: a GUI panel that asks for a pair, shows it in the scene and stores the
answer, so a researcher can judge a pair while orbiting it.

The panel speaks to the web app's own REST API over loopback (``GET /api/pairs/next``, ``POST
/api/viewer/pairs/{id}`` to show the pair, ``POST /api/labels``, ``DELETE /api/labels/{id}``): the
same lease, the same 201/404/409/422 rules and messages, the same store as the labelling page, and
no second copy of them here. Every answer goes under the name typed in the panel (on a server with
``--auth tokens``, with the personal token typed beside it).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import httpx
import viser

if TYPE_CHECKING:
    from app.viewer.view import ResearchView

ANSWERS = (("left", "Left (orange) is better"), ("right", "Right (purple) is better"),
           ("equal", "Equally good"), ("skip", "Skip, can't tell"))
TIMEOUT_S = 60.0  # longer than POST /api/labels waits for the store (45 s)


class LabellingPanel:
    """The "Label in 3-D" folder of a ``ResearchView``'s GUI, for the API at ``api_url``."""

    def __init__(self, view: "ResearchView", api_url: str, tokens: bool = False) -> None:
        self.view = view
        self.client = httpx.Client(base_url=api_url.rstrip("/"), timeout=TIMEOUT_S)
        self.lock = threading.Lock()  # one request at a time from the panel
        self.last: tuple[int, int, str] | None = None  # (label_id, pair_id, annotator) of the last answer
        gui = view.server.gui
        with gui.add_folder("Label in 3-D"):
            self.name = gui.add_text("Your name", initial_value="", hint="the name your labels are stored under")
            self.token = (gui.add_text("Your token", initial_value="", hint="the token of your personal link "
                                       "(this server takes labels only with one)") if tokens else None)
            self.next_button = gui.add_button("Next pair to label", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.answers = {preference: gui.add_button(text, disabled=True) for preference, text in ANSWERS}
            self.undo_button = gui.add_button("Undo last answer", icon=viser.Icon.ARROW_BACK_UP, disabled=True)
            self.status = gui.add_markdown("Type your name, then **Next pair to label** (or open a pair from the "
                                           "labelling page's \"open in 3D\").")

        self.next_button.on_click(lambda _event: self._locked(self.next_pair))
        for preference, button in self.answers.items():
            button.on_click(lambda _event, preference=preference: self._locked(lambda: self.answer(preference)))
        self.undo_button.on_click(lambda _event: self._locked(self.undo))

    def pair_shown(self, pair_id: int | None) -> None:
        """The view shows ``pair_id`` now (None: live rollouts): the answers are live only with a pair."""
        for button in self.answers.values():
            button.disabled = pair_id is None

    def _locked(self, action) -> None:
        if not self.lock.acquire(blocking=False):
            self.status.content = "Still sending the last request…"
            return
        try:
            action()
        except httpx.HTTPError as exc:
            self.status.content = f"The labelling server did not answer ({exc}); is `dipper serve` still running?"
        finally:
            self.lock.release()

    def _annotator(self) -> str | None:
        name = self.name.value.strip()
        if not name:
            self.status.content = "Type **your name** first: your labels are stored under it."
        return name or None

    def _auth(self) -> dict[str, str]:
        """The Authorization header of the token typed in the panel (none without one)."""
        token = self.token.value.strip() if self.token is not None else ""
        return {"Authorization": f"Bearer {token}"} if token else {}

    def _show(self, pair_id: int) -> bool:
        response = self.client.post(f"/api/viewer/pairs/{pair_id}")
        if response.status_code != 200:
            self.status.content = f"Could not show pair {pair_id}: {_detail(response)}"
            return False
        return True

    def next_pair(self) -> None:
        annotator = self._annotator()
        if annotator is None:
            return
        response = self.client.get("/api/pairs/next", params={"annotator": annotator}, headers=self._auth())
        if response.status_code == 204:
            self.status.content = "No pair is waiting for you now; ask again in a moment."
            return
        if response.status_code != 200:
            self.status.content = _detail(response)
            return
        pair_id = response.json()["pair_id"]
        if self._show(pair_id):
            self.status.content = f"Pair **{pair_id}**: which segment made better progress toward the goal?"

    def answer(self, preference: str) -> None:
        annotator, pair_id = self._annotator(), self.view.pair_id
        if annotator is None or pair_id is None:
            return
        response = self.client.post("/api/labels", json={"pair_id": pair_id, "annotator": annotator,
                                                         "preference": preference}, headers=self._auth())
        if response.status_code != 201:
            self.status.content = _detail(response)
            return
        self.last = (response.json()["label_id"], pair_id, annotator)
        self.undo_button.disabled = False
        self.pair_shown(None)  # answered: the answers wake up again with the next pair shown
        self.next_pair()
        self.status.content = f"Stored **{preference}** for pair {pair_id} as {annotator}. " + self.status.content

    def undo(self) -> None:
        if self.last is None:
            return
        label_id, pair_id, annotator = self.last
        response = self.client.delete(f"/api/labels/{label_id}", params={"annotator": annotator},
                                      headers=self._auth())
        if response.status_code != 204:
            self.status.content = _detail(response)
            return
        self.last = None
        self.undo_button.disabled = True
        if self._show(pair_id):
            self.status.content = f"Undone: pair **{pair_id}** again, answer it anew."

    def close(self) -> None:
        self.client.close()


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        detail = None
    return str(detail) if detail else f"{response.status_code} from {response.request.url.path}"
