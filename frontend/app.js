// The labelling page: show a pair of clips in sync, send the annotator's answer once both clips have
// played through, load the next pair; undo the last answer. Talks to the API only: GET /api/pairs/next,
// GET /api/pairs/{id} (the task, and whether both clips start alike), POST /api/labels,
// DELETE /api/labels/{id}, GET /api/stats, /api/annotators/stats, /api/legend, the server-sent events
// of /api/events, and /api/viewer for the 3-D view's link. `?researcher=1` also shows the trainer's figures.
// A personal link (`?annotator=NAME&token=T`, from `dipper annotators add`) is read once: the token is
// kept in this browser and dropped from the address, and every request for pairs and labels carries it.
"use strict";

const NAME_KEY = "dipper.annotator";
const TOKEN_KEY = "dipper.token"; // the annotator's personal token (servers with --auth tokens)
const SPEED_KEY = "dipper.speed";
const HELP_KEY = "dipper.help-seen"; // the instructions open by themselves until closed once
const RESEARCHER = new URLSearchParams(window.location.search).get("researcher") === "1";
const WAIT_RETRY_MS = 5000; // while no pair is ready: ask again this often (and on every SSE event)
const LOOP_JUMP_S = 0.25; // currentTime falling by more than this between two timeupdates = the clip looped

const $ = (id) => document.getElementById(id);
const videos = { left: $("video-left"), right: $("video-right") };

const state = {
  annotator: null,
  pair: null, // the NextPairOut being shown
  loading: null, // the GET /api/pairs/next in flight (a promise), or null
  sending: false, // a POST /api/labels is in flight
  answerable: false, // a pair is shown and no request is in flight
  played: { left: false, right: false }, // which clips of the pair shown have played through once
  watched: new Set(), // pair ids whose clips both played through here (shown again after an undo)
  lastAnswer: null, // {label_id, pair, preference} of the last answer, until undone
  undoing: false, // a DELETE /api/labels/{id} is in flight
  waiting: false, // the API said 204: no pair ready for us
  waitTimer: null,
  sessionLabels: 0,
  clipError: false, // the error shown is about a clip (cleared once both clips play)
  lastTime: new Map(), // video -> last currentTime seen, to notice loops
  paused: false, // the annotator paused the clips (the pause button, p, Space, or the time bar)
};

// ---- messages -------------------------------------------------------------------------------
function showError(text) {
  const box = $("error");
  box.textContent = text;
  box.hidden = !text;
}

function notice(text) {
  $("notice").textContent = text || "";
}

async function apiError(response) {
  // The API answers every error as JSON {"detail": "..."}; fall back to the status line.
  try {
    const body = await response.json();
    if (body && typeof body.detail === "string") return body.detail;
  } catch (_) { /* not JSON */ }
  return `${response.status} ${response.statusText || "error"} from ${new URL(response.url).pathname}`;
}

// ---- annotator name and token ---------------------------------------------------------------
function takeTokenFromUrl() {
  // Keep the link's token in this browser, out of the address bar, history and screenshots.
  const url = new URL(window.location.href);
  const token = (url.searchParams.get("token") || "").trim();
  if (!url.searchParams.has("token")) return;
  if (token) localStorage.setItem(TOKEN_KEY, token);
  url.searchParams.delete("token");
  history.replaceState(null, "", url);
}

function authHeaders(headers = {}) {
  const token = localStorage.getItem(TOKEN_KEY);
  return token ? { ...headers, Authorization: `Bearer ${token}` } : headers;
}

function setAnnotator(name) {
  state.annotator = name;
  localStorage.setItem(NAME_KEY, name);
  const url = new URL(window.location.href);
  if (url.searchParams.has("annotator") && url.searchParams.get("annotator") !== name) {
    url.searchParams.set("annotator", name);
    history.replaceState(null, "", url);
  }
  $("annotator-name").textContent = name;
  $("who-name").hidden = false;
  $("name-form").hidden = true;
  state.sessionLabels = 0;
  $("count-session").textContent = "0";
  refreshAnnotatorTotal();
  loadNext();
}

function askName() {
  $("who-name").hidden = true;
  $("name-form").hidden = false;
  $("name-input").value = state.annotator || "";
  $("name-input").focus();
  setAnswering(false);
}

$("name-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const name = $("name-input").value.trim();
  if (name) setAnnotator(name);
});
$("change-name").addEventListener("click", askName);

// ---- the clips, in sync -----------------------------------------------------------------------
function bothCanPlay() {
  return videos.left.readyState >= 3 && videos.right.readyState >= 3;
}

function restart(video) {
  video.currentTime = 0;
  state.lastTime.set(video, 0);
}

function playBoth() {
  showPaused(false);
  for (const video of Object.values(videos)) {
    restart(video);
    video.play().catch((err) => {
      if (err.name !== "AbortError") showError(`cannot play the clip: ${err.message}`);
    });
  }
}

function onCanPlay() {
  // Start (or, after one clip was reloaded, restart) both together once both can play; not while
  // the annotator holds them paused (a seek of the time bar fires canplay too).
  if (state.pair && !state.paused && bothCanPlay() && (videos.left.paused || videos.right.paused)) {
    if (state.clipError) showError("");
    state.clipError = false;
    playBoth();
    updateControls();
  }
}

const sideOf = (video) => (video === videos.left ? "left" : "right");

function markPlayed(...sides) {
  for (const side of sides) state.played[side] = true;
  if (state.played.left && state.played.right && state.pair) state.watched.add(state.pair.pair_id);
  updateControls();
}

function onTimeUpdate(event) {
  const video = event.target;
  const other = video === videos.left ? videos.right : videos.left;
  const last = state.lastTime.get(video) ?? 0;
  state.lastTime.set(video, video.currentTime);
  if (video === longer() && video.duration > 0 && document.activeElement !== $("scrub")) {
    $("scrub").value = String(Math.round(1000 * video.currentTime / video.duration));
  }
  if (video.currentTime + LOOP_JUMP_S < last) {
    // This clip looped, so it has played through. The longer clip (or either, when equally long)
    // sets the pace: restart the other, which has played through too, so both start again together;
    // a shorter clip loops on its own until then.
    if (!(video.duration + 0.05 < other.duration)) {
      restart(other);
      markPlayed(sideOf(video), sideOf(other));
    } else {
      markPlayed(sideOf(video));
    }
  }
}

async function onVideoError(event) {
  // The <video> element does not say why a clip failed: ask the API (one byte) for its JSON detail.
  const video = event.target;
  const src = video.getAttribute("src");
  if (!state.pair || !src) return;
  const side = video === videos.left ? "left" : "right";
  const response = await fetch(src, { headers: { Range: "bytes=0-0" } }).catch(() => null);
  if (video.getAttribute("src") !== src) return; // the page moved on to another pair
  let retrySeconds = 0;
  if (!response) {
    showError(`cannot reach the server for the ${side} clip; retrying`);
    retrySeconds = WAIT_RETRY_MS / 1000;
  } else if (response.status === 503) { // not rendered yet, or the renderer is busy: Retry-After says when
    retrySeconds = Number(response.headers.get("Retry-After")) || WAIT_RETRY_MS / 1000;
    showError(`${await apiError(response)} (the ${side} clip; trying again in ${retrySeconds} s)`);
  } else if (!response.ok) {
    showError(await apiError(response));
  } else {
    showError(`the ${side} clip cannot be played by this browser (it should be H.264 mp4)`);
  }
  state.clipError = true;
  updateControls(); // a clip that cannot play can still be skipped
  if (retrySeconds) {
    setTimeout(() => { if (video.getAttribute("src") === src) video.load(); }, retrySeconds * 1000);
  }
}

for (const video of Object.values(videos)) {
  video.addEventListener("canplay", onCanPlay);
  video.addEventListener("timeupdate", onTimeUpdate);
  video.addEventListener("error", onVideoError);
}

function setSpeed(rate) {
  for (const video of Object.values(videos)) {
    video.defaultPlaybackRate = rate;
    video.playbackRate = rate;
  }
  localStorage.setItem(SPEED_KEY, String(rate));
  for (const input of document.querySelectorAll('input[name="speed"]')) input.checked = Number(input.value) === rate;
}

for (const input of document.querySelectorAll('input[name="speed"]')) {
  input.addEventListener("change", () => setSpeed(Number(input.value)));
}

function replay() {
  if (state.pair) playBoth();
}
$("replay").addEventListener("click", replay);

// ---- pause and the time bar: both clips stop, or move, together -------------------------------
function longer() {
  return (videos.right.duration || 0) > (videos.left.duration || 0) ? videos.right : videos.left;
}

function showPaused(paused) {
  state.paused = paused;
  const button = $("pause");
  button.setAttribute("aria-pressed", String(paused));
  button.firstChild.textContent = paused ? "▶ Play " : "⏸ Pause ";
}

function setPaused(paused) {
  if (!state.pair) return;
  showPaused(paused);
  for (const video of Object.values(videos)) {
    if (paused) video.pause();
    else video.play().catch((err) => { if (err.name !== "AbortError") showError(`cannot play the clip: ${err.message}`); });
  }
}
$("pause").addEventListener("click", () => setPaused(!state.paused));

$("scrub").addEventListener("input", () => {
  // One moment in both clips: the longer clip's time, the shorter one held at its end past it.
  // lastTime moves with it, so a jump back is not taken for a loop (playing through is not faked).
  if (!state.pair || !(longer().duration > 0)) return;
  setPaused(true);
  const time = (Number($("scrub").value) / 1000) * longer().duration;
  for (const video of Object.values(videos)) {
    const to = Math.min(time, Math.max(0, (video.duration || 0) - 0.01));
    state.lastTime.set(video, to);
    video.currentTime = to;
  }
});

// ---- pairs and answers ----------------------------------------------------------------------
function canAnswer(preference) {
  // An answer waits until both clips have played through once; "skip" also when a clip cannot play.
  if (!state.answerable || !state.pair || state.undoing) return false;
  const watched = state.played.left && state.played.right;
  return watched || (preference === "skip" && state.clipError);
}

const PLAYED_TEXT = { false: "playing…", true: "played ✓" };

function updateControls() {
  for (const button of document.querySelectorAll(".answer")) button.disabled = !canAnswer(button.dataset.preference);
  $("replay").disabled = !state.answerable;
  $("pause").disabled = !state.pair;
  $("scrub").disabled = !state.pair;
  $("open-3d").classList.toggle("disabled", !state.answerable);
  $("undo").disabled = !state.lastAnswer || state.undoing || state.sending;
  const watch = $("watch");
  if (!state.pair) {
    watch.textContent = "";
  } else if (state.played.left && state.played.right) {
    watch.textContent = "Both clips have played: which made better progress?";
  } else {
    watch.textContent = `Watch both clips through once to answer (left ${PLAYED_TEXT[state.played.left]}, ` +
      `right ${PLAYED_TEXT[state.played.right]}).`;
  }
  watch.classList.toggle("ready", state.played.left && state.played.right);
}

function setAnswering(enabled) {
  state.answerable = enabled;
  updateControls();
}

// What "better" means on each task (the scripted teacher's measure, in words), for the instructions.
const TASK_TEXT = {
  maze: "the ball ends nearer the red goal than it started, counting the way around the walls " +
    "(a place behind a wall is farther than it looks).",
  push: "the block is pushed nearer the red goal.",
  pick_and_place: "the block is brought nearer the red goal; picking it up off the table counts as progress.",
  kitchen: "the hand reaches the microwave's handle and the door opens further.",
};
const SCENE_WORD = { maze: "maze" };

function describePairContext(info) {
  // Say plainly whether the two clips begin alike (same-start pairs do), or which of it differs.
  const scene = SCENE_WORD[info.env] || "scene";
  const box = $("pair-context");
  if (info.same_scene && info.same_start && info.same_goal) {
    box.textContent = `Both clips start from the same ${scene}, the same start and the same goal: ` +
      "only what the learner chose differs.";
    box.classList.remove("warn");
  } else {
    const differ = [!info.same_scene && scene, !info.same_start && "start", !info.same_goal && "goal"].filter(Boolean);
    const listed = differ.length > 1 ? `${differ.slice(0, -1).join(", ")} and ${differ[differ.length - 1]}` : differ[0];
    box.textContent = `The two clips have a different ${listed}: judge each by its own progress toward its own goal.`;
    box.classList.add("warn");
  }
  box.hidden = false;
  if (TASK_TEXT[info.env]) $("help-task").textContent = TASK_TEXT[info.env];
}

async function loadPairContext(pair) {
  $("pair-context").hidden = true;
  try {
    const response = await fetch(`/api/pairs/${pair.pair_id}`);
    if (response.ok && state.pair === pair) describePairContext(await response.json());
  } catch (_) { /* the clips still show; the sentence is missing */ }
}

function showPair(pair) {
  state.pair = pair;
  state.clipError = false;
  state.waiting = false;
  $("pair").classList.remove("waiting-state");
  $("waiting").hidden = true;
  // "A" and "B", not the segment ids (a lower id is an older policy: a hint the judge should not
  // have); the ids stay in data-segment and the tooltip, for the researcher
  for (const [side, letter] of [["left", "A"], ["right", "B"]]) {
    const caption = $(`${side}-caption`);
    caption.textContent = letter;
    caption.dataset.segment = String(pair[side].segment_id);
    caption.title = `segment ${pair[side].segment_id}`;
  }
  showPaused(false);
  $("scrub").value = "0";
  const watched = state.watched.has(pair.pair_id); // seen through before an undo: no need to wait again
  state.played = { left: watched, right: watched };
  loadPairContext(pair);
  for (const [side, video] of Object.entries(videos)) {
    video.pause();
    state.lastTime.set(video, 0);
    video.src = pair[side].clip_url;
    video.load();
  }
  const rate = Number(localStorage.getItem(SPEED_KEY)) || 1;
  setSpeed(rate);
  $("pair").setAttribute("aria-busy", "false");
  setAnswering(true);
}

function showWaiting() {
  state.pair = null;
  state.waiting = true;
  for (const video of Object.values(videos)) {
    video.pause();
    video.removeAttribute("src");
    video.load();
  }
  $("left-caption").textContent = "";
  $("right-caption").textContent = "";
  $("pair-context").hidden = true;
  $("pair").classList.add("waiting-state");
  $("pair").setAttribute("aria-busy", "false");
  $("waiting").hidden = false;
  setAnswering(false);
  clearTimeout(state.waitTimer);
  state.waitTimer = setTimeout(loadNext, WAIT_RETRY_MS);
}

function loadNext() {
  if (!state.annotator) return Promise.resolve();
  if (!state.loading) state.loading = fetchNext().finally(() => { state.loading = null; });
  return state.loading;
}

async function fetchNext() {
  clearTimeout(state.waitTimer);
  setAnswering(false);
  $("pair").setAttribute("aria-busy", "true");
  try {
    const response = await fetch(`/api/pairs/next?annotator=${encodeURIComponent(state.annotator)}`,
                                 { headers: authHeaders() });
    if (response.status === 204) {
      showWaiting();
    } else if (response.ok) {
      showError("");
      showPair(await response.json());
    } else {
      showError(await apiError(response));
      if (response.status === 401) return; // no personal token: asking again would not help
      if (response.status !== 422 && response.status !== 403) showWaiting(); // a bad name needs the user; else retry
      else askName();
    }
  } catch (err) {
    showError(`cannot reach the server (${err.message}); retrying every ${WAIT_RETRY_MS / 1000} s`);
    showWaiting();
  }
}

const ANSWER_TEXT = { left: "left is better", right: "right is better", equal: "equally good", skip: "skipped" };

async function answer(preference) {
  if (!canAnswer(preference) || state.sending || state.loading) return;
  state.sending = true;
  setAnswering(false);
  const pair = state.pair;
  try {
    const response = await fetch("/api/labels", {
      method: "POST",
      headers: authHeaders({ "Content-Type": "application/json" }),
      body: JSON.stringify({ pair_id: pair.pair_id, annotator: state.annotator, preference }),
    });
    if (response.status === 201) {
      state.lastAnswer = { label_id: (await response.json()).label_id, pair, preference };
      state.sessionLabels += 1;
      $("count-session").textContent = String(state.sessionLabels);
      showError("");
      notice(`Saved pair ${pair.pair_id}: ${ANSWER_TEXT[preference]}. Press u to undo.`);
      refreshAnnotatorTotal();
      refreshStats();
      await loadNext();
    } else {
      showError(await apiError(response));
      if (response.status === 404 || response.status === 409) await loadNext(); // this pair is done or gone
      else setAnswering(true); // keep the pair; the user may try again
    }
  } catch (err) {
    showError(`the answer was not sent: cannot reach the server (${err.message}); try again`);
    setAnswering(true);
  } finally {
    state.sending = false;
    updateControls();
  }
}

for (const button of document.querySelectorAll(".answer")) {
  button.addEventListener("click", () => answer(button.dataset.preference));
}

async function undo() {
  // Take the last answer back (DELETE /api/labels/{id}); the server then gives that pair back first.
  const last = state.lastAnswer;
  if (!last) {
    notice("Nothing to undo: no answer given since this page opened (or it was undone).");
    return;
  }
  if (state.undoing || state.sending) return;
  state.undoing = true;
  updateControls();
  try {
    await state.loading; // a next pair being fetched would otherwise land after the undone one
    const response = await fetch(
      `/api/labels/${last.label_id}?annotator=${encodeURIComponent(state.annotator)}`,
      { method: "DELETE", headers: authHeaders() });
    if (response.status === 204) {
      state.lastAnswer = null;
      state.sessionLabels = Math.max(0, state.sessionLabels - 1);
      $("count-session").textContent = String(state.sessionLabels);
      showError("");
      notice(`Undone: your answer on pair ${last.pair.pair_id} (${ANSWER_TEXT[last.preference]}). Answer it again.`);
      refreshAnnotatorTotal();
      refreshStats();
      state.undoing = false;
      await loadNext();
    } else {
      showError(await apiError(response));
      if ([403, 404, 409].includes(response.status)) state.lastAnswer = null; // it cannot be undone
    }
  } catch (err) {
    showError(`the undo was not sent: cannot reach the server (${err.message}); try again`);
  } finally {
    state.undoing = false;
    updateControls();
  }
}
$("undo").addEventListener("click", undo);

const KEYS = {
  ArrowLeft: "left", "1": "left",
  ArrowRight: "right", "2": "right",
  ArrowDown: "equal", "=": "equal",
  s: "skip", S: "skip",
};

document.addEventListener("keydown", (event) => {
  if (event.repeat) return;
  const target = event.target;
  if (target instanceof HTMLElement && (target.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName))) {
    if (!(target instanceof HTMLInputElement && ["radio", "range"].includes(target.type))) return; // typing a name
    if (target.type === "range" && event.key.startsWith("Arrow")) return; // arrows move the time bar
  }
  const undoKeys = (event.ctrlKey || event.metaKey) && !event.shiftKey && !event.altKey && (event.key === "z" || event.key === "Z");
  if (undoKeys) {
    event.preventDefault();
    undo();
    return;
  }
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  if (event.key === "u" || event.key === "U") {
    event.preventDefault();
    undo();
  } else if (event.key === "?") {
    event.preventDefault();
    toggleHelp(!$("help").open);
  } else if (event.key === "r" || event.key === "R") {
    event.preventDefault();
    replay();
  } else if (event.key === "p" || event.key === "P" || (event.key === " " && !(target instanceof HTMLButtonElement))) {
    event.preventDefault(); // Space on a focused button presses that button instead
    setPaused(!state.paused);
  } else if (event.key in KEYS) {
    event.preventDefault();
    answer(KEYS[event.key]);
  }
});

// ---- counts ---------------------------------------------------------------------------------
const number = (value) => (typeof value === "number" ? value.toLocaleString("en") : "–");

function showStats(stats) {
  $("count-ready").textContent = number(stats.pairs_ready);
  $("stat-env-steps").textContent = number(stats.env_steps);
  $("stat-dpo-updates").textContent = number(stats.dpo_updates);
  $("stat-success-rate").textContent =
    typeof stats.success_rate === "number" ? `${(100 * stats.success_rate).toFixed(0)} %` : "–";
}

async function refreshStats() {
  try {
    const response = await fetch("/api/stats");
    if (response.ok) showStats(await response.json());
  } catch (_) { /* the event stream or the next answer will bring them */ }
}

async function refreshAnnotatorTotal() {
  if (!state.annotator) return;
  try {
    const response = await fetch(`/api/annotators/stats?annotator=${encodeURIComponent(state.annotator)}`);
    if (response.ok) $("count-total").textContent = number((await response.json()).labels);
  } catch (_) { /* keep the last figure */ }
}

function listenForEvents() {
  const source = new EventSource("/api/events");
  const live = $("live");
  source.addEventListener("open", () => { live.textContent = "● live"; live.classList.add("on"); });
  source.addEventListener("error", () => { live.textContent = "○ reconnecting"; live.classList.remove("on"); });
  source.addEventListener("stats", (event) => {
    const stats = JSON.parse(event.data);
    showStats(stats);
    if (state.waiting && stats.pairs_ready > 0) loadNext();
  });
  source.addEventListener("pairs", () => {
    if (state.waiting) loadNext();
  });
}

// ---- legend ---------------------------------------------------------------------------------
async function loadLegend() {
  const list = $("legend-list");
  try {
    const response = await fetch("/api/legend");
    if (!response.ok) throw new Error(await apiError(response));
    list.replaceChildren(...(await response.json()).map((marker) => {
      const item = document.createElement("li");
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = marker.css_color;
      swatch.setAttribute("aria-hidden", "true");
      const name = document.createElement("strong");
      name.textContent = `${marker.name} sphere`;
      const text = document.createElement("span");
      text.append(name, `: ${marker.description}`);
      item.append(swatch, text);
      item.dataset.marker = marker.name;
      return item;
    }));
  } catch (err) {
    list.replaceChildren(Object.assign(document.createElement("li"), { textContent: `legend unavailable: ${err.message}` }));
  }
}

// ---- the 3-D view (viser, on its own port): "open in 3D" shows the current pair there ---------
async function linkViewer() {
  try {
    const response = await fetch("/api/viewer");
    if (!response.ok) return;
    const viewer = await response.json();
    if (!viewer.running) return;
    const link = $("open-3d");
    link.href = `${window.location.protocol}//${window.location.hostname}:${viewer.port}/`;
    link.hidden = false;
  } catch (_) { /* no 3-D view: the link stays hidden */ }
}

$("open-3d").addEventListener("click", (event) => {
  // The link opens the view in a new tab; the POST tells the view (every open tab) to show the pair.
  if (!state.pair) {
    event.preventDefault();
    return;
  }
  fetch(`/api/viewer/pairs/${state.pair.pair_id}`, { method: "POST", keepalive: true }).then(async (response) => {
    if (!response.ok) showError(await apiError(response));
  }).catch((err) => showError(`cannot reach the 3-D view: ${err.message}`));
});

// ---- instructions ---------------------------------------------------------------------------
function toggleHelp(open) {
  $("help").open = open;
}

$("help").addEventListener("toggle", () => {
  if (!$("help").open) localStorage.setItem(HELP_KEY, "1");
});
$("help-close").addEventListener("click", () => toggleHelp(false));

// ---- start ----------------------------------------------------------------------------------
function start() {
  for (const figure of document.querySelectorAll(".researcher")) figure.hidden = !RESEARCHER;
  toggleHelp(!localStorage.getItem(HELP_KEY));
  setAnswering(false);
  setSpeed(Number(localStorage.getItem(SPEED_KEY)) || 1);
  loadLegend();
  linkViewer();
  refreshStats();
  listenForEvents();
  takeTokenFromUrl();
  const fromUrl = (new URLSearchParams(window.location.search).get("annotator") || "").trim();
  const name = fromUrl || (localStorage.getItem(NAME_KEY) || "").trim();
  if (name) setAnnotator(name);
  else askName();
}

start();
