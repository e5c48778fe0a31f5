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
let serverDown = false;   // the state stream broke: everything shown is the last state, not now
// Live: results by frame, so a preview gets its own frame's boxes.  Previews come every few frames
// and after their result; the newest result's boxes over an older picture sat off the target.
const overlayOf = new Map();
const OVERLAYS_KEPT = 64;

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
  const r = overlayResult();
  canvas.dataset.overlayFrame = r ? String(r.frame) : "";
  if (r) {
    for (const o of r.objects || []) strokeBox(o, "#0cf", [4, 3]);
    strokeBox(r.window, "#fc0", [8, 4]);
    strokeBox(r.track, "#0f0");
  }
  const ct = last && last.camera_tracking;
  if (ct && ct.rect && !(r && r.track)) {
    strokeBox([ct.rect[0] * w - 0.5, ct.rect[1] * h - 0.5, (ct.rect[2] - ct.rect[0]) * w, (ct.rect[3] - ct.rect[1]) * h], "#0a0", [2, 2]);
  }
  const note = canvasNote();
  if (note) {
    // the picture is not now: dimmed under a line that says why, so it is not read as live
    if (note.dim) { ctx.fillStyle = "rgba(0,0,0,0.45)"; ctx.fillRect(0, 0, w, h); }
    ctx.fillStyle = note.colour; ctx.font = `bold ${Math.round(h / 20)}px sans-serif`;
    ctx.fillText(note.text, w * 0.03, h * 0.08);
  }
  if (aim) {
    const a = Math.max(8, w / 40);
    ctx.strokeStyle = "#f33"; ctx.lineWidth = 2; ctx.beginPath();
    ctx.moveTo(aim.x - a, aim.y); ctx.lineTo(aim.x + a, aim.y); ctx.moveTo(aim.x, aim.y - a); ctx.lineTo(aim.x, aim.y + a);
    ctx.stroke();
  }
  // the box on its way, dashed, until its answer: it went on release, and for the seconds an ACK
  // took (4 s to a timeout) nothing showed what was pending
  for (const [d, dash] of [[pendingBox, [6, 4]], [drag, []]]) {
    if (!d) continue;
    ctx.setLineDash(dash); ctx.strokeStyle = "#f33"; ctx.lineWidth = 2;
    ctx.strokeRect(Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.abs(d.x1 - d.x0), Math.abs(d.y1 - d.y0));
    ctx.setLineDash([]);
  }
}

// The boxes to draw over the picture: live, those of the picture's own frame when known, else the
// newest (canvasNote says they are newer than the picture); review: the frame's own.
function overlayResult() {
  const newest = last && last.result;
  if (mode !== "live" || imageFrame === null) return newest;
  return overlayOf.get(imageFrame) || newest;
}

function rememberOverlay(r) {
  if (!r || overlayOf.has(r.frame)) return;
  overlayOf.set(r.frame, r);
  while (overlayOf.size > OVERLAYS_KEPT) overlayOf.delete(overlayOf.keys().next().value);
}

// How old the picture on screen is (s), live: the capture-time gap to the newest result, that
// result's on-board latency (capture -> send) and the time since it arrived.  Previews that
// stopped while results went on left a 3 s old picture under live numbers with nothing to say so;
// without the latency a picture 3.7 s old on a loaded companion computer read "0.4 s old".
function pictureAge() {
  if (mode !== "live" || !last || imageT === null) return null;
  const r = last.result, L = last.link;
  const gap = r && r.t_us !== null && r.t_us !== undefined ? Math.max(0, (r.t_us - imageT) / 1e6) : 0;
  const latency = r && r.latency_ms !== null && r.latency_ms !== undefined ? r.latency_ms / 1000 : 0;
  const since = last.result_age_s !== null && last.result_age_s !== undefined ? last.result_age_s
    : (L && L.lost && L.age_s !== null ? L.age_s : 0);
  return gap + latency + since;
}
const ageClass = (age_s) => (age_s === null ? "" : age_s > PICTURE_OLD_S ? "bad" : age_s > PICTURE_STALE_S ? "warn" : "");
const PICTURE_STALE_S = 1.0, PICTURE_OLD_S = 3.0;

// The line over the picture when it is not live (null: it is)
function canvasNote() {
  if (mode !== "live" || !last) return null;
  const age = pictureAge();
  const old = age === null ? "" : ` – picture ${fmt(age, 1)} s old`;
  if (serverDown) return { text: "GROUND STATION SERVER UNREACHABLE – last picture, not live", colour: "#f66", dim: true };
  if (last.link && last.link.lost) return { text: "LINK LOST" + (old || " – last picture") + ", not live", colour: "#f66", dim: true };
  if (age !== null && age > PICTURE_STALE_S) return { text: `picture ${fmt(age, 1)} s old`, colour: age > PICTURE_OLD_S ? "#f66" : "#fc6", dim: false };
  const r = overlayResult();
  if (r && imageFrame !== null && r.frame !== imageFrame) return { text: `boxes of frame ${r.frame}, picture frame ${imageFrame}`, colour: "#fc6", dim: false };
  return null;
}

let heldImage = null;      // a preview that arrived during a drag: shown when the drag ends
let loadingFrame = null;
let imageRequests = 0, shownRequest = 0;  // previews numbered in the order they were asked for

let imageT = null;         // the shown preview's capture time (µs), live

function showImage(img, frame, seq, t_us = null) {
  image = img; imageFrame = frame; shownRequest = seq; imageT = t_us;
  canvas.dataset.frame = String(frame);  // the frame the operator sees (and the commands name)
  draw();
}

function loadImage(url, frame, t_us = null) {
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
    if (drag) heldImage = { img, frame, seq, t_us }; else showImage(img, frame, seq, t_us);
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
  const live = s.mode === "live";
  // live, with the downlink gone (or the page's own server): every value the downlink brought is
  // the last one heard, not now; greyed ("stale") and aged, and nothing in green.  The red alarm
  // alone left "tracking" and "status ok" in green beside it.
  const lost = live && !!(s.link && s.link.lost);
  const dlStale = lost || (live && serverDown);
  const ago = serverDown ? " (last; server unreachable)" :
    lost ? ` (last, ${s.link.age_s === null ? "never heard" : fmt(s.link.age_s, 1) + " s ago"})` : "";
  const vehicleSilent = live && (serverDown || (s.alarms || []).some((a) => a.kind === "vehicle"));
  document.body.classList.toggle("stale", dlStale);
  const dl = (cls) => (dlStale ? "stale" : cls);
  // the camera's own status (5 Hz, the vehicle link) is now even with the downlink gone
  const ts = s.tracking_state || (r && r.track ? "tracking" : "idle");
  const trackStale = live && (serverDown || (lost && !s.camera_tracking));
  const restarted = live && s.restart_notice && ts !== "tracking";
  setText("tracking-state", ts === "unknown" && lost ? "unknown (link lost)" :
          ts + (restarted ? " (onboard restarted: target lost, select again)" : "") + (trackStale ? ago : ""),
          trackStale ? "stale" : ts === "lost" || restarted ? "bad" : ts === "tracking" ? "ok" : "");
  setText("score", r ? fmt(r.score, 3) : "–", dl(""));
  setText("track-box", r && r.track ? r.track.map((v) => v.toFixed(0)).join(", ") : "", dl(""));  // units: the row's label
  setText("frame", r ? String(r.frame) + ago : "–", dl(""));
  setText("status", r ? r.status + ago : "–", dl(r && r.status !== "ok" ? "warn" : "ok"));
  setText("ms", r ? fmt(r.ms, 1, " ms") : "–", dl(""));
  // coloured as the picture's age is: the latency alone makes a picture that old
  setText("latency", r ? fmt(r.latency_ms, 0, " ms") : "–",
          dl(live && r && r.latency_ms !== null ? ageClass(r.latency_ms / 1000) : ""));
  // the frame's own values, else the vehicle's; live with the downlink gone, the vehicle's while it
  // is heard (they are now), else whichever is known, greyed
  const v = s.vehicle;
  const vehicleFirst = lost && v && !vehicleSilent;
  const pick = (fromR, fromV) => {
    const a = [r && fromR(r) !== null ? { v: fromR(r), stale: dlStale, ofFrame: true } : null,
               v && fromV(v) !== null ? { v: fromV(v), stale: vehicleSilent } : null];
    return (vehicleFirst ? a[1] || a[0] : a[0] || a[1]) || null;
  };
  // the frame's value from telemetry its status calls stale ("stale height (7826 ms, …)"): the
  // last one heard, held; shown as fresh beside that status it read as now
  const staleFor = (x, what) => {
    const m = x && x.ofFrame && r.status ? r.status.match(new RegExp(`stale ${what} \\((\\d+) ms`)) : null;
    return m ? ` (stale ${fmt(Number(m[1]) / 1000, 1)} s)` : "";
  };
  const alt = pick((x) => x.height_m, (x) => x.altitude_m), altStale = staleFor(alt, "height");
  setText("alt", alt ? fmt(alt.v, 1, " m") + altStale : "–", alt && (alt.stale || altStale) ? "stale" : "");
  const yaw = pick((x) => x.yaw_deg, (x) => x.yaw_deg), yawStale = staleFor(yaw, "attitude");
  setText("yaw", yaw ? fmt(yaw.v, 1, "°") + yawStale : "–", yaw && (yaw.stale || yawStale) ? "stale" : "");
  // the frame's own fix (live: the one sent with the result; review: the log's /vehicle/location),
  // else the vehicle's last; a log from before that topic has neither
  const fix = pick((x) => (x.lat_deg !== null && x.lon_deg !== null ? [x.lat_deg, x.lon_deg] : null),
                   (x) => (x.lat_deg !== null && x.lon_deg !== null ? [x.lat_deg, x.lon_deg] : null));
  setText("position", fix ? `${fix.v[0].toFixed(6)}, ${fix.v[1].toFixed(6)}` : "unknown", fix && fix.stale ? "stale" : "");
  if (!live) return;
  const onboard = s.onboard && !s.onboard.stale ? s.onboard : null;  // the last STATUS is not now
  // the rate results arrive, not the camera's: a catch-up burst read "26.3 fps" on a 15 fps camera
  setText("fps", fmt(s.fps, 1, " results/s arriving") + (onboard && onboard.fps !== null ? ` (onboard ${fmt(onboard.fps, 1)} fps)` : ""),
          serverDown ? "stale" : "");
  setText("budget", onboard ? `${onboard.budget_misses} (dropped ${onboard.dropped_frames})` :
          (r && r.budget_flags.length ? r.budget_flags.join(", ") : "–"), dl(""));
  const L = s.link;
  // the age is the server's: with the server gone it stops counting, and a frozen "0.22 s" in
  // green read as a live link
  if (serverDown) setText("age", "unknown: ground station server unreachable", "bad");
  else setText("age", L.age_s === null ? "never" : fmt(L.age_s, 2, " s"), L.lost ? "bad" : "ok");
  const age = pictureAge();
  setText("picture", imageFrame === null ? "none yet" : `frame ${imageFrame}` + (age === null ? "" : `, ${fmt(age, 1)} s old`),
          ageClass(age));
  // the last 5 s is what the link does now; the session's total stayed high (and yellow) for
  // minutes after one outage on a link that was fine again
  // with the link lost the loss is not known (it is counted from the gaps a later datagram
  // closes): "0.0 %" read through a total outage
  const rl = L.recent_loss;
  setText("loss", (L.lost ? "unknown (link lost)" : rl === null || rl === undefined ? "–" : `${(100 * rl).toFixed(1)} %`) + " (last 5 s); " +
          `session ${(100 * L.loss).toFixed(1)} % (${L.lost_datagrams} lost, ${L.bad} bad, ${L.duplicates} dup, ${L.reordered} late)`,
          serverDown || L.lost ? "stale" : rl !== null && rl !== undefined && rl > 0.05 ? "warn" : "");
  const vc = vehicleSilent ? "stale" : "";
  setText("gps", v.gps_fix === null ? "–" : `fix ${v.gps_fix}` + (v.satellites !== null ? `, ${v.satellites} sats` : ""), vc);
  setText("battery", v.battery_pct === null && v.battery_v === null ? "–" :
          [v.battery_pct !== null ? `${v.battery_pct.toFixed(0)} %` : null, v.battery_v !== null ? `${v.battery_v.toFixed(2)} V` : null].filter(Boolean).join(", "), vc);
  // "enabled" with the vehicle silent read as if a command would get through
  setText("cmd-link", !s.commands.enabled ? "off (no --vehicle)" :
          (s.commands.signing ? "enabled, signed" : "enabled, unsigned") + (vehicleSilent ? " – vehicle not heard" : ""),
          s.commands.enabled && vehicleSilent ? "bad" : "");
  const alarms = (serverDown ? [{ kind: "server", text: "GROUND STATION SERVER UNREACHABLE (last state shown)" }] : [])
    .concat(s.alarms || []);
  showAlarms(alarms);
  // the server's last command, unless the page failed to send a newer one (that line stays), or
  // the page has one on its way that the server has not recorded yet: its record is then the one
  // before, whose "accepted" read as the new box's (a command sent before our newest POST is not
  // ours: its age is more than the time since that POST)
  const c = s.command;
  const ours = c && (postStarted === null || c.age_s * 1000 <= performance.now() - postStarted + 50);
  // another page's box replaced ours: its record (sent before that answer) is not our box's
  if (c && replacedAt !== null && performance.now() - c.age_s * 1000 <= replacedAt + 50) return;
  if (c && ours && commandKey(c) !== unsentOver) {
    unsentOver = null; replacedAt = null;
    showAck(c.name, c.result, c.reason, c.age_s, c.outcome, c.outcome_kind, !!c.page && c.page !== PAGE_NAME);
  }
}

// performance.now() when another page's newer box replaced ours (null: none since our last POST)
let replacedAt = null;

// The header's alarms: red while any is an alarm, yellow for notes alone (the frame budget's
// routine skips raised the same red banner as stale telemetry, nearly all flight on a busy
// companion computer).  One line (style.css): the whole text in the title.
function showAlarms(alarms) {
  const el = $("alarm");
  el.replaceChildren(...alarms.flatMap((a, i) => {
    const span = document.createElement("span");
    span.className = a.level === "info" ? "note" : "";
    span.textContent = a.text;
    return i ? [document.createTextNode("  •  "), span] : [span];
  }));
  el.title = alarms.map((a) => a.text).join("\n");
  el.classList.toggle("hidden", alarms.length === 0);
  el.classList.toggle("info", alarms.length > 0 && alarms.every((a) => a.level === "info"));
  el.dataset.kinds = alarms.map((a) => a.kind).join(",");
}

// A command the page could not send, or the server refused, is newer than the server's last one,
// which each state update carries: its line stays until the server reports another command (or
// the next is sent).
let unsentOver = null;
const commandKey = (c) => JSON.stringify(c ? [c.name, c.params, c.result, c.attempts] : null);

// A result older than this is said to be old (after a reload, the last session's "denied" was
// shown as if it were the answer to something just done)
const ACK_OLD_S = 10;

// `outcome`: the engine's word on an accepted pick (link_model.command_outcome), which came in one
// frame's status only: "accepted" stood in green over a pick the engine had refused
// `other`: the command came from another page (its `page` is not ours): the ack line said its
// "accepted" as if it were this page's box
function showAck(name, result, reason, age_s = null, outcome = null, outcomeKind = null, other = false) {
  const el = $("ack");
  const bare = name.replaceAll("_", " ");
  const label = bare + (other ? " (another page)" : "");
  const old = age_s !== null && age_s !== undefined && result !== "pending" && age_s > ACK_OLD_S;
  // a refusal names the command itself ("track point refused: …"): not twice
  const said = result.startsWith(bare + " ") ? result.slice(bare.length + 1) : result;
  el.textContent = `${label}: ${said}` + (reason ? ` (${reason})` : "") + (outcome ? `, then ${outcome}` : "") +
    (old ? ` – ${age_s < 120 ? Math.round(age_s) + " s" : Math.round(age_s / 60) + " min"} ago` : "");
  const cls = outcome ? (outcomeKind === "refused" || outcomeKind === "restart" || outcomeKind === "lost" ? "bad" : "pending") :
    result === "accepted" ? "accepted" : result === "pending" ? "pending" : "bad";
  el.className = "ack " + (old ? "old" : cls);
}

// ------------------------------------------------------------------------------------ live

// the onboard's run (link_model.runs): its frame numbers start again after a restart, and the old
// run's boxes of frame N were drawn over the new run's picture N (a green box on empty grass)
let liveRun = null;
function newRun() {
  overlayOf.clear();
  image = null; imageFrame = null; imageT = null; heldImage = null; loadingFrame = null;
  shownRequest = imageRequests;  // a preview of the old run still on its way is not shown
  canvas.dataset.frame = "";
}

function onLiveState(s) {
  if (liveRun !== null && s.run !== liveRun) newRun();
  liveRun = s.run;
  last = s;
  rememberOverlay(s.result);
  if (s.preview) rememberOverlay(s.preview.result);
  renderPanel(s);
  // the server answers ?f= with that frame's preview or 404 (never a newer one under N's name)
  if (s.preview && s.preview.frame !== imageFrame) loadImage(api("/api/preview.jpg", { f: s.preview.frame }), s.preview.frame, s.preview.t_us);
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

// performance.now() of the newest POST not yet answered (null: none): until the server has recorded
// it, its last command is the one before (renderPanel)
let postStarted = null;
let pendingBox = null;  // the box (canvas pixels) of the newest POST, drawn dashed until answered

// This page's own name, sent with each command (link_model.CommandRecord.page), kept over a
// reload of this tab (sessionStorage) and only then: a duplicated tab, or one opened from this
// page, starts with a copy of this tab's sessionStorage, and the two had one name
const PAGE_NAME = (() => {
  const fresh = () => Array.from(crypto.getRandomValues(new Uint8Array(8)), (b) => b.toString(16).padStart(2, "0")).join("");
  try {
    const nav = performance.getEntriesByType("navigation")[0];
    let name = nav && nav.type === "reload" ? sessionStorage.getItem("teletrack-page") : null;
    if (!name) { name = fresh(); sessionStorage.setItem("teletrack-page", name); }
    return name;
  } catch (e) { return fresh(); }  // storage refused (a private window's settings): this load's own
})();

async function post(path, body, box = null) {
  body = { ...body, page: PAGE_NAME };
  unsentOver = null; replacedAt = null;
  const started = postStarted = performance.now();
  pendingBox = box;
  draw();
  try {
    await postAndShow(path, body, started);
  } finally {
    if (postStarted === started) { postStarted = null; pendingBox = null; draw(); }  // a newer one's still on its way: it holds
  }
}

async function postAndShow(path, body, started) {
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
  // a newer box replaced this one before the vehicle answered: ours, the newer one's line
  // (pending, then its ack) is the one that matters, not this one's shown as a failure in between;
  // another page's, this page showed that box's "accepted" as its own
  if (data.result === "superseded") {
    if (postStarted !== started) return;
    replacedAt = performance.now();
    showAck(data.command, "replaced by a newer selection (another page)");
    return;
  }
  showAck(data.command, data.result);
}

// `rect`: the canvas's place when the drag began; the box is drawn on the picture where it was
// then (a header that grew during the drag moved the canvas and cut the box sent)
function canvasPoint(ev, rect = canvas.getBoundingClientRect()) {
  return [(ev.clientX - rect.left) / rect.width * canvas.width, (ev.clientY - rect.top) / rect.height * canvas.height];
}

canvas.addEventListener("pointerdown", (ev) => {
  if (mode !== "live" || ev.button > 0) return;
  const rect = canvas.getBoundingClientRect();
  const [x, y] = canvasPoint(ev, rect);
  drag = { x0: x, y0: y, x1: x, y1: y, rect };
  // a pointer already gone (lifted as it came down) cannot be captured: the drag still ends with
  // its pointerup or pointercancel
  try { canvas.setPointerCapture(ev.pointerId); } catch (e) { /* not captured */ }
});
canvas.addEventListener("pointermove", (ev) => {
  if (!drag) return;
  [drag.x1, drag.y1] = canvasPoint(ev, drag.rect);
  draw();
});
canvas.addEventListener("pointerup", (ev) => {
  if (!drag) return;
  [drag.x1, drag.y1] = canvasPoint(ev, drag.rect);
  const d = drag; drag = null;
  select(d);
  showHeld();
  draw();
});

const POINT_RADIUS = 0.02;

// Send the selection `d` ({x0, y0, x1, y1}, canvas pixels): a point where it is (nearly) one, else
// the rectangle
function select(d) {
  const W = canvas.width, H = canvas.height;
  const clamp = (v) => Math.min(1, Math.max(0, v));
  // the preview drawn on, so the onboard starts the target there (none shown: it decides)
  const shown = imageFrame === null ? {} : { frame: imageFrame };
  showAck("command", "pending");
  if (Math.abs(d.x1 - d.x0) < 4 && Math.abs(d.y1 - d.y0) < 4) {
    const r = POINT_RADIUS * W;  // the square the onboard makes of a point (onboard point_roi)
    post("/api/track/point", { x: clamp(d.x0 / W), y: clamp(d.y0 / H), radius: POINT_RADIUS, ...shown },
         { x0: d.x0 - r, y0: d.y0 - r, x1: d.x0 + r, y1: d.y0 + r });
  } else {
    post("/api/track/rectangle", {
      x1: clamp(Math.min(d.x0, d.x1) / W), y1: clamp(Math.min(d.y0, d.y1) / H),
      x2: clamp(Math.max(d.x0, d.x1) / W), y2: clamp(Math.max(d.y0, d.y1) / H), ...shown,
    }, { x0: d.x0, y0: d.y0, x1: d.x1, y1: d.y1 });
  }
}

// the preview that came during the drag, now that it is over
function showHeld() {
  if (heldImage) { showImage(heldImage.img, heldImage.frame, heldImage.seq, heldImage.t_us); heldImage = null; }
}

// A drag the browser took over (pointercancel: a touch it took for a pan or zoom) or whose pointer
// capture was lost, or that the operator called off (Escape): nothing is sent, the red box goes and
// the held preview is shown.  Without it a cancelled touch left the drag open for good: no command,
// a red box, and every new preview held "until the drag ends".  After pointerup drag is already
// null: lostpointercapture then does nothing.
function cancelDrag() {
  if (!drag) return;
  drag = null;
  showHeld();
  draw();
}
canvas.addEventListener("pointercancel", cancelDrag);
canvas.addEventListener("lostpointercapture", cancelDrag);
document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape") { cancelDrag(); if (aim) { aim = null; draw(); } }
});

// Keyboard selection (the canvas takes the focus: Tab): the arrow keys move a crosshair (Shift:
// ten times as far), Enter or Space selects the point under it on the picture shown, as a click
// does.  Without it a keyboard-only operator (or one whose trackpad failed) could stop tracking but
// never start it.
let aim = null;  // {x, y} in canvas pixels while aiming by keyboard
const AIM_STEP_PX = 4;
canvas.addEventListener("keydown", (ev) => {
  if (mode !== "live") return;
  const step = AIM_STEP_PX * (ev.shiftKey ? 10 : 1);
  const move = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] }[ev.key];
  if (move) {
    aim = aim || { x: canvas.width / 2, y: canvas.height / 2 };
    aim.x = Math.min(canvas.width - 1, Math.max(0, aim.x + move[0]));
    aim.y = Math.min(canvas.height - 1, Math.max(0, aim.y + move[1]));
    ev.preventDefault();  // not a page scroll
    draw();
  } else if ((ev.key === "Enter" || ev.key === " ") && aim) {
    ev.preventDefault();
    select({ x0: aim.x, y0: aim.y, x1: aim.x, y1: aim.y });
  }
});
canvas.addEventListener("blur", () => { if (aim) { aim = null; draw(); } });
$("stop").addEventListener("click", () => { showAck("stop_tracking", "pending"); post("/api/stop", {}); });

function startLive() {
  const es = new EventSource(api("/api/events"));  // reconnects by itself
  es.onmessage = (ev) => { serverDown = false; onLiveState(JSON.parse(ev.data)); };
  es.onerror = () => {
    // the last state stays on screen, marked as the last (renderPanel, canvasNote): its ages are
    // the server's and stop counting
    serverDown = true;
    if (last) renderPanel(last);
    const el = $("alarm");
    if (!last) { el.textContent = "GROUND STATION SERVER UNREACHABLE"; el.classList.remove("hidden"); }
    draw();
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

// The timeline's marks (meta.commands, meta.outcomes): the operator's commands, and the engine's
// word on a pick, which is in one frame's status only (a refusal was found only by scrubbing onto
// its frame); the tooltip says what and when, a click goes to its frame.
function drawMarks() {
  const box = $("marks"), at = (pos) => (review.frames > 1 ? pos / (review.frames - 1) * 100 : 50);
  const when = (m) => `t = ${fmt(m.t_s, 2, " s")}`;
  const marks = [
    ...review.commands.map((c) => [c, "cmd " + c.kind, (c.kind === "select" ? "target selection" : "stop tracking") +
      ` at ${when(c)}, ` + (c.frame === null ? "after the log's last frame" : `taken with frame ${c.frame}`) +
      (c.box ? `: box ${c.box.map((v) => v.toFixed(0)).join(", ")} px` : "") +
      (c.picked_frame !== null && c.picked_frame !== undefined ? ` (drawn on frame ${c.picked_frame})` : "")]),
    ...review.outcomes.map((o) => [o, "word " + o.kind, `frame ${o.frame}, ${when(o)}: ${o.text}` +
      (o.frames > 1 ? ` (on ${o.frames} frames)` : "")]),
  ];
  for (const [m, cls, text] of marks) {
    const b = document.createElement("button");
    b.type = "button";
    b.className = "mark " + cls;
    b.style.left = `${at(m.pos)}%`;
    b.title = text;
    b.setAttribute("aria-label", text);
    b.dataset.pos = String(m.pos);
    b.addEventListener("click", () => { $("timeline").value = String(m.pos); requestReviewFrame(m.pos); });
    box.appendChild(b);
  }
}

async function startReview() {
  review = await fetchRetrying("/api/review/meta");
  if (review === null) return;
  let skipped = 0;  // once, not a sum over the flight's frames at every frame shown
  reviewSkippedSoFar = review.series.budget_skipped.map((v) => (skipped += v));
  let missed = 0;  // the service's own count, where the log says what it was measured against
  reviewMissesSoFar = review.series.budget_miss ? review.series.budget_miss.map((v) => (missed += v)) : null;
  for (const el of document.querySelectorAll(".live-only")) el.classList.add("hidden");
  for (const el of document.querySelectorAll(".review-only")) el.classList.remove("hidden");
  const tl = $("timeline");
  tl.max = String(review.frames - 1);
  tl.addEventListener("input", () => requestReviewFrame(Number(tl.value)));
  drawMarks();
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

// GET a JSON answer, retrying (0.5 s, doubling to 5 s) while the server cannot be reached or
// answers an error, and saying so: a station restarting, or one dropped connection, left the page
// at "connecting…" for good with an uncaught error.  null: the token is wrong (said, no retry).
async function fetchRetrying(path) {
  for (let wait = 500; ; wait = Math.min(5000, wait * 2)) {
    try {
      const res = await fetch(api(path));
      if (res.status === 401) { $("mode").textContent = "access token missing or wrong (open the URL with ?token=…)"; return null; }
      if (res.ok) return await res.json();
      $("mode").textContent = `connecting… (HTTP ${res.status}, retrying)`;
    } catch (e) {
      $("mode").textContent = "connecting… (ground station server unreachable, retrying)";
    }
    await new Promise((done) => setTimeout(done, wait));
  }
}

(async () => {
  const s = await fetchRetrying("/api/state");
  if (s === null) return;
  mode = s.mode;
  document.body.dataset.mode = mode;
  if (mode === "review") { startReview(); return; }
  $("mode").textContent = "live";
  onLiveState(s);
  startLive();
})();
