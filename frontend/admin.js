// The admin page: the annotators' table (GET /api/annotators), labels against pairs over time with the
// budget's ETA (GET /api/annotators/timeline) and the store's and trainer's figures (GET /api/stats).
// The admin token is asked for once and kept in this tab's sessionStorage. "Personal links" makes an
// annotator's link (POST /api/annotators) and shows it once.
"use strict";

const TOKEN_KEY = "dipper.admin-token";
const REFRESH_MS = 5000;
const $ = (id) => document.getElementById(id);
const number = (value) => (typeof value === "number" ? value.toLocaleString("en") : "–");
const share = (value) => (typeof value === "number" ? `${(100 * value).toFixed(0)} %` : "–");

function showError(text) {
  $("error").textContent = text || "";
  $("error").hidden = !text;
}

async function detail(response) {
  try {
    const body = await response.json();
    if (body && typeof body.detail === "string") return body.detail;
  } catch (_) { /* not JSON */ }
  return `${response.status} from ${new URL(response.url).pathname}`;
}

function askForToken(message) {
  sessionStorage.removeItem(TOKEN_KEY);
  $("token-form").hidden = false;
  $("signed-in").hidden = true;
  showError(message || "");
}

async function get(path, token) {
  const response = await fetch(path, token ? { headers: { Authorization: `Bearer ${token}` } } : {});
  if (response.status === 401) {
    askForToken(await detail(response));
    return null;
  }
  if (!response.ok) throw new Error(await detail(response));
  return response.json();
}

function cell(row, text) {
  const td = document.createElement("td");
  td.textContent = text;
  row.append(td);
}

function showAnnotators(rows) {
  const body = $("annotators").tBodies[0];
  body.replaceChildren();
  if (!rows.length) {
    const row = body.insertRow();
    cell(row, "no labels yet");
    row.cells[0].colSpan = 7;
    return;
  }
  for (const a of rows) {
    const row = body.insertRow();
    row.dataset.annotator = a.annotator;
    cell(row, a.annotator);
    cell(row, number(a.labels));
    cell(row, number(a.strict_labels));
    cell(row, share(a.teacher_agreement));
    cell(row, share(a.peer_agreement));
    cell(row, typeof a.median_seconds_per_label === "number" ? a.median_seconds_per_label.toFixed(1) : "–");
    cell(row, new Date(a.last_label_at).toLocaleString());
  }
}

const SVG = "http://www.w3.org/2000/svg";
function svg(name, attributes) {
  const node = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, value);
  return node;
}

function plot(line) {
  // cumulative labels and pairs against time, one polyline each, axes labelled with the totals
  const box = $("plot"), width = 800, height = 240, left = 50, bottom = 24, top = 10, right = 10;
  box.replaceChildren();
  const buckets = line.buckets;
  let pairs = 0, labels = 0;
  const cumulative = buckets.map((b) => ({ t: Date.parse(b.start), pairs: (pairs += b.pairs), labels: (labels += b.labels) }));
  const t0 = cumulative[0].t, t1 = cumulative[cumulative.length - 1].t + 1000 * line.bucket_seconds;
  const most = Math.max(1, pairs, labels);
  const x = (t) => left + ((t - t0) / Math.max(1, t1 - t0)) * (width - left - right);
  const y = (v) => height - bottom - (v / most) * (height - bottom - top);
  box.append(svg("line", { x1: left, y1: y(0), x2: width - right, y2: y(0), class: "axis" }));
  box.append(svg("line", { x1: left, y1: y(0), x2: left, y2: top, class: "axis" }));
  for (const [value, anchor] of [[0, y(0)], [most, y(most)]]) {
    const label = svg("text", { x: left - 6, y: anchor + 4, "text-anchor": "end", class: "tick" });
    label.textContent = number(value);
    box.append(label);
  }
  const minutes = svg("text", { x: width - right, y: height - 6, "text-anchor": "end", class: "tick" });
  minutes.textContent = `${((t1 - t0) / 60000).toFixed(0)} min`;
  box.append(minutes);
  for (const series of ["pairs", "labels"]) {
    const points = cumulative.map((c) => `${x(c.t + 1000 * line.bucket_seconds).toFixed(1)},${y(c[series]).toFixed(1)}`);
    box.append(svg("polyline", { points: [`${x(t0)},${y(0)}`, ...points].join(" "), class: `series ${series}` }));
  }
}

function showFigures(stats, line) {
  $("fig-labels").textContent = number(stats.labels);
  $("fig-pairs").textContent = number(stats.pairs);
  $("fig-ready").textContent = number(stats.pairs_ready);
  const per = `/min over ${line.rate_minutes.toFixed(0)} min`;
  $("fig-label-rate").textContent = `${line.labels_per_minute.toFixed(1)} ${per}`;
  $("fig-pair-rate").textContent = `${line.pairs_per_minute.toFixed(1)} ${per}`;
  $("fig-budget").textContent = line.label_budget === null ? "–"
    : `${number(line.labels_left)} of ${number(line.label_budget)}` +
      (line.eta_minutes === null ? " (no labels coming)" : ` · ETA ${line.eta_minutes.toFixed(0)} min`);
  $("fig-alpha").textContent = stats.agreement_alpha === null
    ? `– (${number(stats.pairs_answered_twice)} pairs answered twice)`
    : `${stats.agreement_alpha.toFixed(2)} over ${number(stats.pairs_answered_twice)} pairs`;
  $("fig-env-steps").textContent = number(stats.env_steps);
  $("fig-dpo-updates").textContent = number(stats.dpo_updates);
  $("fig-success").textContent = share(stats.success_rate);
}

let timer = null;
async function refresh() {
  clearTimeout(timer);
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (!token) return askForToken();
  try {
    const [annotators, line, stats] = await Promise.all(
      [get("/api/annotators", token), get("/api/annotators/timeline", token), get("/api/stats")]);
    if (!annotators || !line || !stats) return;
    $("token-form").hidden = true;
    $("signed-in").hidden = false;
    showError("");
    showAnnotators(annotators);
    showFigures(stats, line);
    plot(line);
    $("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
  } catch (error) {
    showError(`could not refresh: ${error.message}`);
  }
  timer = setTimeout(refresh, REFRESH_MS);
}

$("token-form").addEventListener("submit", (event) => {
  event.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, $("token-input").value.trim());
  $("token-input").value = "";
  refresh();
});
$("link-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (!token) return askForToken("open the page with the admin token first");
  const name = $("link-name").value.trim();
  const response = await fetch("/api/annotators", {
    method: "POST",
    headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}` },
    body: JSON.stringify({ annotator: name }),
  });
  const out = $("link-made");
  out.replaceChildren();
  if (response.status === 401) return askForToken(await detail(response));
  if (response.status !== 201) {
    showError(await detail(response));
    return;
  }
  showError("");
  const made = await response.json();
  const link = document.createElement("a");
  link.href = made.url;
  link.textContent = made.url;
  out.append(`${made.annotator}'s link (give it to them; it is not shown again): `, link);
  $("link-name").value = "";
});
$("forget-token").addEventListener("click", () => { clearTimeout(timer); askForToken(); });
refresh();
