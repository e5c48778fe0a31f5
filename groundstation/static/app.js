// teletrack ground station page: one canvas (preview + overlays), a panel, commands, review timeline.
// Plain JS, no build step.  Live: state arrives by Server-Sent Events (/api/events).
// Review: /api/review/meta once, then /api/review/frame?i=N while scrubbing.
"use strict";

const token = new URLSearchParams(location.search).get("token");
const api = (path, params = {}) => {
  const q = new URLSearchParams(params);
  if (token) q.set("token", token);
  const s = q.toString();
  return path + (s ? "?" + s : "");
};
const $ = (id) => document.getElementById(id);
const canvas = $("preview");
const ctx = canvas.getContext("2d");
const fmt = (v, d = 1, unit = "") => (v === null || v === undefined ? "–" : Number(v).toFixed(d) + unit);

let mode = null;          // "live" | "review"
let image = null;         // the preview Image drawn under the overlays
let imageFrame = null;
let last = null;          // last state / frame answer
let drag = null;          // {x0, y0, x1, y1} in canvas pixels while selecting
let review = null;        // review meta

// ------------------------------------------------------------------------------------ drawing

function imageSize(state) {
  if (state && state.image_size) return state.image_size;
  if (image && image.naturalWidth) return [image.naturalWidth, image.naturalHeight];
  return [canvas.width, canvas.height];
}

function strokeBox(b, colour, dash = []) {
  if (!b) return;
  ctx.setLineDash(dash);
  ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1.5, canvas.width / 400);
  // boxes are [x, y, w, h] with x, y the top-left pixel's centre: its edge is half a pixel out
  ctx.strokeRect(b[0] + 0.5, b[1] + 0.5, b[2], b[3]);
  ctx.setLineDash([]);
}

function draw() {
  const [w, h] = imageSize(last);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, w, h);
  if (image && image.complete && image.naturalWidth) ctx.drawImage(image, 0, 0, w, h);
  else {
    ctx.fillStyle = "#666"; ctx.font = `${Math.round(h / 24)}px sans-serif`;
    ctx.fillText("no preview from the onboard yet (overlays only)", w * 0.03, h * 0.06);
  }
  const r = last && last.result;
  if (r) {
    for (const o of r.objects || []) strokeBox(o, "#0cf", [4, 3]);
    strokeBox(r.window, "#fc0", [8, 4]);
    strokeBox(r.track, "#0f0");
  }
  const ct = last && last.camera_tracking;
  if (ct && ct.rect && !(r && r.track)) {
    strokeBox([ct.rect[0] * w - 0.5, ct.rect[1] * h - 0.5, (ct.rect[2] - ct.rect[0]) * w, (ct.rect[3] - ct.rect[1]) * h], "#0a0", [2, 2]);
  }
  if (drag) {
    ctx.strokeStyle = "#f33"; ctx.lineWidth = 2;
    ctx.strokeRect(Math.min(drag.x0, drag.x1), Math.min(drag.y0, drag.y1), Math.abs(drag.x1 - drag.x0), Math.abs(drag.y1 - drag.y0));
  }
}

let heldImage = null;      // a preview that arrived during a drag: shown when the drag ends
let loadingFrame = null;
let imageRequests = 0, shownRequest = 0;  // previews numbered in the order they were asked for

function showImage(img, frame, seq) {
  image = img; imageFrame = frame; shownRequest = seq;
  canvas.dataset.frame = String(frame);  // the frame the operator sees (and the commands name)
  draw();
}

function loadImage(url, frame) {
  if (frame === loadingFrame) return;
  loadingFrame = frame;
  const seq = ++imageRequests;
  const img = new Image();
  img.onload = () => {
    if (loadingFrame === frame) loadingFrame = null;
    // on a slow link several are in flight and can land out of order: one asked for before the
    // picture on screen (or the one held) would put an older preview back under newer overlays
    if (seq <= shownRequest || (heldImage && heldImage.seq > seq)) return;
    // the operator is drawing on the picture on screen: it stays until the drag ends
    if (drag) heldImage = { img, frame, seq }; else showImage(img, frame, seq);
  };
  img.onerror = () => { if (loadingFrame === frame) loadingFrame = null; };
  img.src = url;
}

// ------------------------------------------------------------------------------------ panel

function setText(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  if (cls !== undefined) el.className = cls;
}

function renderPanel(s) {
  const r = s.result;
  setText("tracking-state", s.tracking_state || (r && r.track ? "tracking" : "idle"),
          (s.tracking_state === "lost") ? "bad" : (s.tracking_state === "tracking" ? "ok" : ""));
  setText("score", r ? fmt(r.score, 3) : "–");
  setText("track-box", r && r.track ? r.track.map((v) => v.toFixed(0)).join(", ") : "");
  setText("frame", r ? String(r.frame) : "–");
  setText("status", r ? r.status : "–", r && r.status !== "ok" ? "warn" : "ok");
  setText("ms", r ? fmt(r.ms, 1, " ms") : "–");
  setText("latency", r ? fmt(r.latency_ms, 0, " ms") : "–");
  setText("alt", r && r.height_m !== null ? fmt(r.height_m, 1, " m") :
          (s.vehicle ? fmt(s.vehicle.altitude_m, 1, " m") : "–"));
  setText("yaw", r && r.yaw_deg !== null ? fmt(r.yaw_deg, 1, "°") :
          (s.vehicle ? fmt(s.vehicle.yaw_deg, 1, "°") : "–"));
  // the frame's own fix (live: the one sent with the result; review: the log's /vehicle/location),
  // else the vehicle's last; a log from before that topic has neither
  const fix = r && r.lat_deg !== null && r.lon_deg !== null ? [r.lat_deg, r.lon_deg] :
    (s.vehicle && s.vehicle.lat_deg !== null && s.vehicle.lon_deg !== null ? [s.vehicle.lat_deg, s.vehicle.lon_deg] : null);
  setText("position", fix ? `${fix[0].toFixed(6)}, ${fix[1].toFixed(6)}` : "unknown");
  if (s.mode !== "live") return;
  const onboard = s.onboard && !s.onboard.stale ? s.onboard : null;  // the last STATUS is not now
  setText("fps", fmt(s.fps, 1, " fps") + (onboard && onboard.fps !== null ? ` (onboard ${fmt(onboard.fps, 1)})` : ""));
  setText("budget", onboard ? `${onboard.budget_misses} (dropped ${onboard.dropped_frames})` :
          (r && r.budget_flags.length ? r.budget_flags.join(", ") : "–"));
  const L = s.link;
  setText("age", L.age_s === null ? "never" : fmt(L.age_s, 2, " s"), L.lost ? "bad" : "ok");
  setText("loss", `${(100 * L.loss).toFixed(1)} % (${L.lost_datagrams} lost, ${L.bad} bad, ${L.duplicates} dup, ${L.reordered} late)`,
          L.loss > 0.05 ? "warn" : "");
  const v = s.vehicle;
  setText("gps", v.gps_fix === null ? "–" : `fix ${v.gps_fix}` + (v.satellites !== null ? `, ${v.satellites} sats` : ""));
  setText("battery", v.battery_pct === null && v.battery_v === null ? "–" :
          [v.battery_pct !== null ? `${v.battery_pct.toFixed(0)} %` : null, v.battery_v !== null ? `${v.battery_v.toFixed(2)} V` : null].filter(Boolean).join(", "));
  setText("cmd-link", s.commands.enabled ? (s.commands.signing ? "enabled, signed" : "enabled, unsigned") : "off (no --vehicle)");
  const alarms = s.alarms || [];
  const el = $("alarm");
  el.textContent = alarms.map((a) => a.text).join("  •  ");
  el.classList.toggle("hidden", alarms.length === 0);
  el.dataset.kinds = alarms.map((a) => a.kind).join(",");
  // the server's last command, unless the page failed to send a newer one: that line stays
  if (s.command && commandKey(s.command) !== unsentOver) { unsentOver = null; showAck(s.command.name, s.command.result, s.command.reason); }
}

// A command the page could not send, or the server refused, is newer than the server's last one,
// which each state update carries: its line stays until the server reports another command (or
// the next is sent).
let unsentOver = null;
const commandKey = (c) => JSON.stringify(c ? [c.name, c.params, c.result, c.attempts] : null);

function showAck(name, result, reason) {
  const el = $("ack");
  el.textContent = `${name.replaceAll("_", " ")}: ${result}` + (reason ? ` (${reason})` : "");
  el.className = "ack " + (result === "accepted" ? "accepted" : result === "pending" ? "pending" : "bad");
}

// ------------------------------------------------------------------------------------ live

function onLiveState(s) {
  last = s;
  renderPanel(s);
  if (s.preview && s.preview.frame !== imageFrame) loadImage(api("/api/preview.jpg", { f: s.preview.frame }), s.preview.frame);
  draw();
}

// the server's name for each command (its acks and state use these), also where a POST fails
const COMMAND_OF_PATH = { "/api/track/rectangle": "track_rectangle", "/api/track/point": "track_point", "/api/stop": "stop_tracking" };

// a command that went nowhere: its line stays over the state updates' last command (unsentOver),
// or the next update, a tenth of a second later, would put that command's ack over it
function showFailed(path, why) {
  unsentOver = commandKey(last && last.command);
  showAck(COMMAND_OF_PATH[path], why);
}

async function post(path, body) {
  unsentOver = null;
  let res;
  try {
    res = await fetch(api(path), { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  } catch (e) {
    // the page's own server gone (or the network between): the operator must know the command
    // went nowhere, not be left with a box drawn and nothing said
    showFailed(path, "not sent: ground station server unreachable");
    return;
  }
  let data = {};
  try { data = await res.json(); } catch (e) { /* empty */ }
  // refused before it went out (a bad box, no link): kept like an unsent one
  if (!res.ok) { showFailed(path, data.error || `HTTP ${res.status}`); return; }
  // a newer box replaced this one before the vehicle answered: the newer one's line (pending,
  // then its ack) is the one that matters, not this one's shown as a failure in between
  if (data.result === "superseded") return;
  showAck(data.command, data.result);
}

function canvasPoint(ev) {
  const rect = canvas.getBoundingClientRect();
  return [(ev.clientX - rect.left) / rect.width * canvas.width, (ev.clientY - rect.top) / rect.height * canvas.height];
}

canvas.addEventListener("pointerdown", (ev) => {
  if (mode !== "live") return;
  const [x, y] = canvasPoint(ev);
  drag = { x0: x, y0: y, x1: x, y1: y };
  canvas.setPointerCapture(ev.pointerId);
});
canvas.addEventListener("pointermove", (ev) => {
  if (!drag) return;
  [drag.x1, drag.y1] = canvasPoint(ev);
  draw();
});
canvas.addEventListener("pointerup", (ev) => {
  if (!drag) return;
  [drag.x1, drag.y1] = canvasPoint(ev);
  const d = drag; drag = null;
  const W = canvas.width, H = canvas.height;
  const clamp = (v) => Math.min(1, Math.max(0, v));
  // the preview drawn on, so the onboard starts the target there (none shown: it decides)
  const shown = imageFrame === null ? {} : { frame: imageFrame };
  showAck("command", "pending");
  if (Math.abs(d.x1 - d.x0) < 4 && Math.abs(d.y1 - d.y0) < 4) {
    post("/api/track/point", { x: clamp(d.x0 / W), y: clamp(d.y0 / H), radius: 0.02, ...shown });
  } else {
    post("/api/track/rectangle", {
      x1: clamp(Math.min(d.x0, d.x1) / W), y1: clamp(Math.min(d.y0, d.y1) / H),
      x2: clamp(Math.max(d.x0, d.x1) / W), y2: clamp(Math.max(d.y0, d.y1) / H), ...shown,
    });
  }
  if (heldImage) { showImage(heldImage.img, heldImage.frame, heldImage.seq); heldImage = null; }
  draw();
});
$("stop").addEventListener("click", () => { showAck("stop_tracking", "pending"); post("/api/stop", {}); });

function startLive() {
  const es = new EventSource(api("/api/events"));
  es.onmessage = (ev) => onLiveState(JSON.parse(ev.data));
  es.onerror = () => {
    const el = $("alarm");
    el.textContent = "GROUND STATION SERVER UNREACHABLE";
    el.classList.remove("hidden");
  };
}

// ------------------------------------------------------------------------------------ review

function plot(el, values, cursor) {
  const c = el.getContext("2d"), w = el.width, h = el.height;
  c.fillStyle = "#000"; c.fillRect(0, 0, w, h);
  const nums = values.filter((v) => v !== null);
  c.fillStyle = "#888"; c.font = "11px sans-serif";
  if (!nums.length) { c.fillText(el.dataset.label + ": not logged", 4, 12); return; }
  let lo = Math.min(0, ...nums), hi = Math.max(...nums);
  if (hi <= lo) hi = lo + 1;
  c.strokeStyle = "#6cf"; c.lineWidth = 1; c.beginPath();
  let pen = false;
  values.forEach((v, i) => {
    if (v === null) { pen = false; return; }
    const x = values.length > 1 ? i / (values.length - 1) * w : w / 2, y = h - 2 - (v - lo) / (hi - lo) * (h - 16);
    if (pen) c.lineTo(x, y); else c.moveTo(x, y);
    pen = true;
  });
  c.stroke();
  c.fillText(`${el.dataset.label} (max ${hi.toFixed(2)})`, 4, 12);
  if (cursor !== null) {
    const x = values.length > 1 ? cursor / (values.length - 1) * w : w / 2;
    c.strokeStyle = "#f33"; c.beginPath(); c.moveTo(x, 0); c.lineTo(x, h); c.stroke();
  }
}

function drawPlots(pos) {
  for (const el of document.querySelectorAll(".plot")) {
    const key = el.dataset.series;
    let vals = review.series[key];
    if (key === "budget_skipped") vals = vals.map((v, i) => v + 0.5 * review.series.degraded[i]);
    plot(el, vals, pos);
  }
}

// The log's own frame rate at `pos`: the results over the second before it (a live page shows
// the rate it receives; the log knows when each frame was captured).
function reviewRate(pos) {
  const t = review.series.t_s;
  if (t[pos] === null) return null;
  let i = pos;
  while (i > 0 && t[i - 1] !== null && t[pos] - t[i - 1] <= 1.0) i--;
  return pos > i && t[pos] > t[i] ? (pos - i) / (t[pos] - t[i]) : null;
}

// frames the budget took work from, up to and including each frame of the log (its own count, not
// the service's budget misses, which follow where the log records their period)
let reviewSkippedSoFar = [];
let reviewMissesSoFar = null;  // the service's budget misses up to each frame (null: not in the log)

// One frame's fetch at a time, the newest position wanted next: where a fetch takes longer than
// the flight's frame gap (a slow link), playing and scrubbing skip the frames in between and keep
// the pace, instead of queueing a fetch per frame or dropping every answer as stale.
let reviewWanted = null, reviewFetching = false;
function requestReviewFrame(pos) {
  reviewWanted = pos;
  if (reviewFetching) return;
  reviewFetching = true;
  (async () => {
    try {
      while (reviewWanted !== null) {
        const next = reviewWanted;
        reviewWanted = null;
        const frame = review.series.frame[next];
        let f = null, problem = null;
        try {
          const res = await fetch(api("/api/review/frame", { i: frame }));
          if (res.ok) f = await res.json();
          else problem = `REVIEW SERVER: ${res.status} ${res.statusText} for frame ${frame}`;
        } catch (e) {
          problem = "REVIEW SERVER UNREACHABLE";
        }
        const el = $("alarm");  // the next frame that arrives clears it
        el.textContent = problem || "";
        el.classList.toggle("hidden", problem === null);
        if (f !== null) showReviewFrame(next, f);
      }
    } finally {
      reviewFetching = false;
    }
  })();
}

function showReviewFrame(pos, f) {
  const frame = review.series.frame[pos];
  last = f;
  renderPanel(f);
  const rate = reviewRate(pos), skipped = reviewSkippedSoFar[pos];
  setText("fps", rate === null ? "–" : fmt(rate, 1, " fps"));
  setText("budget", `${skipped} frame${skipped === 1 ? "" : "s"} so far` +
          (review.series.budget_skipped[pos] ? " (this one too)" : "") +
          (reviewMissesSoFar ? `; ${reviewMissesSoFar[pos]} budget miss` +
           `${reviewMissesSoFar[pos] === 1 ? "" : "es"}` : ""));
  $("frame-label").textContent = `frame ${frame} (${pos + 1}/${review.frames})  t = ${fmt(review.series.t_s[pos], 2, " s")}`;
  if (f.preview && f.preview.frame !== imageFrame) loadImage(api("/api/review/preview.jpg", { i: f.preview.frame }), f.preview.frame);
  draw();
  drawPlots(pos);
  document.body.dataset.reviewFrame = String(frame);
}

async function startReview() {
  review = await (await fetch(api("/api/review/meta"))).json();
  let skipped = 0;  // once, not a sum over the flight's frames at every frame shown
  reviewSkippedSoFar = review.series.budget_skipped.map((v) => (skipped += v));
  let missed = 0;  // the service's own count, where the log says what it was measured against
  reviewMissesSoFar = review.series.budget_miss ? review.series.budget_miss.map((v) => (missed += v)) : null;
  for (const el of document.querySelectorAll(".live-only")) el.classList.add("hidden");
  for (const el of document.querySelectorAll(".review-only")) el.classList.remove("hidden");
  const tl = $("timeline");
  tl.max = String(review.frames - 1);
  tl.addEventListener("input", () => requestReviewFrame(Number(tl.value)));
  // Play at the flight's own pace: each step waits the capture-time gap to the next result
  // (a frame dropped live is a longer wait), within 20-500 ms.
  let timer = null;
  const step = () => {
    const next = (Number(tl.value) + 1) % review.frames, after = next + 1, t = review.series.t_s;
    tl.value = String(next);
    requestReviewFrame(next);
    const gap = after < review.frames && t[after] !== null && t[next] !== null
      ? (t[after] - t[next]) * 1000 : 100;
    timer = setTimeout(step, Math.min(500, Math.max(20, gap)));
  };
  $("play").addEventListener("click", () => {
    if (timer) { clearTimeout(timer); timer = null; $("play").textContent = "▶"; return; }
    $("play").textContent = "❚❚";
    step();
  });
  $("mode").textContent = `review: ${review.file}` + (review.complete ? "" : " (log truncated or damaged)");
  requestReviewFrame(0);
}

// ------------------------------------------------------------------------------------ start

(async () => {
  const res = await fetch(api("/api/state"));
  if (res.status === 401) { $("mode").textContent = "access token missing or wrong (open the URL with ?token=…)"; return; }
  const s = await res.json();
  mode = s.mode;
  document.body.dataset.mode = mode;
  if (mode === "review") { startReview(); return; }
  $("mode").textContent = "live";
  onLiveState(s);
  startLive();
})();
