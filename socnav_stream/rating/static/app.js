// socnav rating app: pages, top-down canvas animation of the episode, continuous slider. No build step.
"use strict";

const TOKEN = decodeURIComponent(location.pathname.replace(/^\/r\//, "").split("/")[0] || "");
const $ = (id) => document.getElementById(id);
const PAGES = ["loading", "error", "welcome", "consent", "instructions", "demographics", "rating", "done"];
const COUNTRIES = ("AD AE AF AG AI AL AM AO AQ AR AS AT AU AW AX AZ BA BB BD BE BF BG BH BI BJ BL BM BN BO BQ BR " +
  "BS BT BV BW BY BZ CA CC CD CF CG CH CI CK CL CM CN CO CR CU CV CW CX CY CZ DE DJ DK DM DO DZ EC EE EG EH ER ES " +
  "ET FI FJ FK FM FO FR GA GB GD GE GF GG GH GI GL GM GN GP GQ GR GS GT GU GW GY HK HM HN HR HT HU ID IE IL IM IN " +
  "IO IQ IR IS IT JE JM JO JP KE KG KH KI KM KN KP KR KW KY KZ LA LB LC LI LK LR LS LT LU LV LY MA MC MD ME MF MG " +
  "MH MK ML MM MN MO MP MQ MR MS MT MU MV MW MX MY MZ NA NC NE NF NG NI NL NO NP NR NU NZ OM PA PE PF PG PH PK PL " +
  "PM PN PR PS PT PW PY QA RE RO RS RU RW SA SB SC SD SE SG SH SI SJ SK SL SM SN SO SR SS ST SV SX SY SZ TC TD TF " +
  "TG TH TJ TK TL TM TN TO TR TT TV TW TZ UA UG UM US UY UZ VA VC VE VG VI VN VU WF WS YE YT ZA ZM ZW").split(" ");

let state = null;      // the server's view of this rater
let item = null;       // current position: {position, count, context, answer, next, scene}
let value = null;      // slider value in [0, 1], null until set
let anim = null;       // animation state
let revealedAt = null; // performance.now() when the slider appeared
let replays = 0;

function show(name) {
  for (const p of PAGES) $("page-" + p).hidden = p !== name;
  document.body.dataset.page = name;
}

function fail(msg) { $("error-text").textContent = msg; show("error"); }

async function api(path, body) {
  const opts = { headers: { "Authorization": "Bearer " + TOKEN } };
  if (body !== undefined) {
    opts.method = "POST";
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const res = await fetch(path, opts);
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) throw new Error((data && data.error) || ("HTTP " + res.status));
  return data;
}

async function refresh() {
  state = await api("/api/state");
  route();
}

function route() {
  const p = state.page;
  if (p === "welcome") { show("welcome"); return; }
  if (p === "rating") { startRating(); return; }
  show(p);
}

// ------------------------------------------------------------------ intro pages

function setupIntro() {
  $("welcome-next").addEventListener("click", () => {
    $("ethics").textContent = state.ethics || "";
    show("consent");
  });
  $("consent-box").addEventListener("change", () => { $("consent-next").disabled = !$("consent-box").checked; });
  $("consent-next").addEventListener("click", async () => {
    try { state = await api("/api/consent", { accept: true }); route(); } catch (e) { fail(e.message); }
  });
  $("instructions-next").addEventListener("click", async () => {
    try { state = await api("/api/instructions", { seen: true }); route(); } catch (e) { fail(e.message); }
  });
  let names = null;
  try { names = new Intl.DisplayNames(["en"], { type: "region" }); } catch (e) { names = null; }
  const opts = COUNTRIES.map((c) => [c, names ? (names.of(c) || c) : c]).sort((a, b) => a[1].localeCompare(b[1]));
  const sel = $("country");
  sel.appendChild(new Option("choose…", ""));
  for (const [code, name] of opts) sel.appendChild(new Option(name + " (" + code + ")", code));
  $("demo-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const age = Number($("age").value);
    const country = $("country").value;
    const gender = $("gender").value;
    if (!country || !gender || !Number.isInteger(age) || age < 18 || age > 120) {
      $("demo-problem").textContent = "Please choose a country and a gender, and give an age between 18 and 120.";
      return;
    }
    try { state = await api("/api/demographics", { country, age, gender }); route(); }
    catch (e) { $("demo-problem").textContent = e.message; }
  });
}

// ------------------------------------------------------------------ rating loop

async function startRating() {
  show("rating");
  await load(state.next);
}

async function load(position) {
  stopAnimation();
  $("rate-problem").textContent = "";
  $("send-confirm").hidden = true;
  $("cancel-confirm").hidden = true;
  item = await api("/api/item/" + position);
  value = item.answer === null || item.answer === undefined ? null : item.answer;
  replays = 0;
  revealedAt = null;
  $("context").textContent = item.context;
  $("counter").textContent = counterText(item.position);
  $("prev").disabled = item.position === 0;
  anim = { t: 0, playing: false, ended: false, last: null, scene: item.scene, view: viewOf(item.scene) };
  $("scene").dataset.ended = "false";
  $("scene").dataset.playing = "false";
  $("scene").dataset.position = String(item.position);
  $("play-hint").hidden = false;
  $("replay").hidden = true;
  // a stored answer (after "prev") is shown at once; a new item hides the slider until the animation ends
  $("slider-box").hidden = value === null;
  drawScene(0);
  drawSlider();
}

function counterText(q) {
  const m = state.milestone || 50;
  const step = Math.max(m, Math.ceil((q + 1) / m) * m);
  return (q + 1) + "/" + Math.min(step, state.count) + " (up to " + state.count + ")";
}

function play() {
  if (!anim || anim.playing) return;
  if (anim.ended) replays += 1;
  anim.t = 0;
  anim.playing = true;
  anim.last = null;
  $("scene").dataset.playing = "true";
  $("play-hint").hidden = true;
  requestAnimationFrame(tick);
}

function tick(now) {
  if (!anim || !anim.playing) return;
  if (anim.last !== null) anim.t += ((now - anim.last) / 1000) * (state.speed || 1);
  anim.last = now;
  const frames = anim.scene.frames;
  const end = frames.length ? frames[frames.length - 1].t : 0;
  if (anim.t >= end) {
    anim.t = end;
    drawScene(end);
    anim.playing = false;
    $("scene").dataset.playing = "false";
    if (!anim.ended) {
      anim.ended = true;
      $("scene").dataset.ended = "true";
      $("slider-box").hidden = false;
      revealedAt = performance.now();
      drawSlider();
    }
    $("replay").hidden = false;
    return;
  }
  drawScene(anim.t);
  requestAnimationFrame(tick);
}

function stopAnimation() { if (anim) anim.playing = false; }

async function next() {
  if (value === null) { $("rate-problem").textContent = "Please give a rating first."; return; }
  if (!anim.ended && item.answer === null) { $("rate-problem").textContent = "Please watch the animation first."; return; }
  const tta = revealedAt === null ? null : Math.max(0, (performance.now() - revealedAt) / 1000);
  try {
    state = await api("/api/answer", { position: item.position, score: value, time_to_answer: tta, replays,
                                       watched: true });
  } catch (e) { $("rate-problem").textContent = e.message; return; }
  const m = state.milestone || 50;
  if ((item.position + 1) % m === 0 && item.position + 1 < state.count) {
    $("milestone").textContent = "Thank you for " + (item.position + 1) + " ratings! You can continue or send now.";
    $("milestone").hidden = false;
  } else {
    $("milestone").hidden = true;
  }
  if (state.page === "done") { show("done"); return; }
  await load(Math.min(item.position + 1, state.next));
}

function setupRating() {
  const canvas = $("scene");
  canvas.addEventListener("click", play);
  $("replay").addEventListener("click", play);
  document.addEventListener("keydown", (ev) => {
    if (document.body.dataset.page !== "rating") return;
    if (ev.code === "Space" && document.activeElement !== $("slider")) { ev.preventDefault(); play(); }
  });
  $("next").addEventListener("click", next);
  $("prev").addEventListener("click", async () => { if (item && item.position > 0) await load(item.position - 1); });
  $("send").addEventListener("click", () => { $("send-confirm").hidden = false; });
  $("send-no").addEventListener("click", () => { $("send-confirm").hidden = true; });
  $("send-yes").addEventListener("click", async () => {
    try { state = await api("/api/finish", { confirm: true }); show("done"); } catch (e) { fail(e.message); }
  });
  $("cancel").addEventListener("click", () => { $("cancel-confirm").hidden = false; });
  $("cancel-no").addEventListener("click", () => { $("cancel-confirm").hidden = true; });
  $("cancel-yes").addEventListener("click", async () => {
    try { state = await api("/api/cancel", { confirm: true }); $("cancel-confirm").hidden = true; route(); }
    catch (e) { fail(e.message); }
  });
  const slider = $("slider");
  let dragging = false;
  const setFrom = (ev) => {
    const r = slider.getBoundingClientRect();
    const x = ((ev.clientX - r.left) / r.width) * slider.width;
    value = Math.min(1, Math.max(0, (x - TRACK[0]) / (TRACK[1] - TRACK[0])));
    $("rate-problem").textContent = "";
    drawSlider();
  };
  slider.addEventListener("pointerdown", (ev) => { dragging = true; slider.setPointerCapture(ev.pointerId); setFrom(ev); });
  slider.addEventListener("pointermove", (ev) => { if (dragging) setFrom(ev); });
  slider.addEventListener("pointerup", () => { dragging = false; });
  slider.addEventListener("keydown", (ev) => {
    const step = ev.shiftKey ? 0.1 : 0.01;
    if (ev.key === "ArrowLeft" || ev.key === "ArrowRight") {
      ev.preventDefault();
      value = Math.min(1, Math.max(0, (value === null ? 0.5 : value) + (ev.key === "ArrowRight" ? step : -step)));
      drawSlider();
    }
  });
}

// ------------------------------------------------------------------ drawing

const TRACK = [40, 600];

function drawSlider() {
  const c = $("slider");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const y = 26;
  const grad = g.createLinearGradient(TRACK[0], 0, TRACK[1], 0);
  grad.addColorStop(0, "#d33"); grad.addColorStop(0.5, "#dc3"); grad.addColorStop(1, "#3a3");
  g.fillStyle = grad;
  g.fillRect(TRACK[0], y - 4, TRACK[1] - TRACK[0], 8);
  g.fillStyle = "#333";
  g.font = "14px system-ui, sans-serif";
  g.textAlign = "center";
  for (const [v, label, align] of [[0, "extremely bad", "left"], [0.5, "fair", "center"],
                                   [1, "extremely good", "right"]]) {
    const x = TRACK[0] + v * (TRACK[1] - TRACK[0]);
    g.fillRect(x - 1, y + 6, 2, 8);
    g.textAlign = align;
    g.fillText(label, v === 0 ? 4 : (v === 1 ? c.width - 4 : x), y + 32);
  }
  c.setAttribute("aria-valuenow", value === null ? "" : value.toFixed(3));
  c.dataset.value = value === null ? "" : String(value);
  if (value === null) return;
  const x = TRACK[0] + value * (TRACK[1] - TRACK[0]);
  const red = Math.round(220 * (1 - value) + 40 * value), green = Math.round(50 * (1 - value) + 170 * value);
  g.beginPath();
  g.arc(x, y, 12, 0, 2 * Math.PI);
  g.fillStyle = "rgb(" + red + "," + green + ",50)";
  g.fill();
  g.lineWidth = 2; g.strokeStyle = "#222"; g.stroke();
}

function viewOf(scene) {
  const c = $("scene");
  const [x0, y0, x1, y1] = scene.bounds;
  const s = Math.min(c.width / Math.max(x1 - x0, 1e-3), c.height / Math.max(y1 - y0, 1e-3));
  const ox = (c.width - s * (x1 - x0)) / 2, oy = (c.height - s * (y1 - y0)) / 2;
  return { s, px: (x) => ox + (x - x0) * s, py: (y) => c.height - oy - (y - y0) * s };
}

function frameAt(frames, t) {
  let lo = 0, hi = frames.length - 1;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (frames[mid].t <= t) lo = mid; else hi = mid - 1; }
  return lo;
}

function shapePath(g, v, x, y, a, kind, width, length) {
  g.beginPath();
  if (kind === "circle") { g.arc(v.px(x), v.py(y), Math.max(2, (length / 2) * v.s), 0, 2 * Math.PI); return; }
  const hl = length / 2, hw = width / 2, c = Math.cos(a), s = Math.sin(a);
  const pts = [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]];
  pts.forEach(([lx, ly], i) => {
    const X = v.px(x + c * lx - s * ly), Y = v.py(y + s * lx + c * ly);
    if (i === 0) g.moveTo(X, Y); else g.lineTo(X, Y);
  });
  g.closePath();
}

function heading(g, v, x, y, a, len) {
  g.beginPath();
  g.moveTo(v.px(x), v.py(y));
  g.lineTo(v.px(x + len * Math.cos(a)), v.py(y + len * Math.sin(a)));
  g.stroke();
}

function drawScene(t) {
  const c = $("scene"), g = c.getContext("2d");
  g.fillStyle = "#fff";
  g.fillRect(0, 0, c.width, c.height);
  if (!anim || !anim.scene.frames.length) return;
  const sc = anim.scene, v = anim.view, frames = sc.frames, k = frameAt(frames, t), f = frames[k];
  g.strokeStyle = "#111"; g.lineWidth = 3;
  for (const [x1, y1, x2, y2] of sc.walls) {
    g.beginPath(); g.moveTo(v.px(x1), v.py(y1)); g.lineTo(v.px(x2), v.py(y2)); g.stroke();
  }
  const [gx, gy, ga, gpos, gang] = f.goal;
  g.fillStyle = "rgba(40,170,60,0.25)"; g.strokeStyle = "#2a2"; g.lineWidth = 2;
  g.beginPath(); g.arc(v.px(gx), v.py(gy), Math.max(4, Math.max(gpos, 0.1) * v.s), 0, 2 * Math.PI); g.fill(); g.stroke();
  if (gang < Math.PI) heading(g, v, gx, gy, ga, 0.5);
  for (const [, , ox, oy, oa, kind, w, l] of f.objects) {
    g.fillStyle = "#bbb"; g.strokeStyle = "#777"; g.lineWidth = 1;
    shapePath(g, v, ox, oy, oa, kind, w, l); g.fill(); g.stroke();
  }
  g.strokeStyle = "rgba(30,90,200,0.6)"; g.lineWidth = 2; g.beginPath();
  for (let i = 0; i <= k; i++) {
    const [rx, ry] = frames[i].robot;
    if (i === 0) g.moveTo(v.px(rx), v.py(ry)); else g.lineTo(v.px(rx), v.py(ry));
  }
  g.stroke();
  for (const [, hx, hy, ha] of f.people) {
    g.fillStyle = "#f90"; g.strokeStyle = "#a50"; g.lineWidth = 2;
    g.beginPath(); g.arc(v.px(hx), v.py(hy), Math.max(4, 0.25 * v.s), 0, 2 * Math.PI); g.fill(); g.stroke();
    g.strokeStyle = "#000"; heading(g, v, hx, hy, ha, 0.45);
  }
  const [rx, ry, ra] = f.robot, [kind, w, l] = sc.robot_shape;
  g.fillStyle = "#3b6fd8"; g.strokeStyle = "#123"; g.lineWidth = 2;
  shapePath(g, v, rx, ry, ra, kind, w, l); g.fill(); g.stroke();
  g.strokeStyle = "#fff"; heading(g, v, rx, ry, ra, Math.max(l / 2, 0.2));
  g.fillStyle = "#444"; g.font = "12px system-ui, sans-serif"; g.textAlign = "right";
  g.fillText(f.t.toFixed(1) + " s", c.width - 8, 16);
}

// ------------------------------------------------------------------ start

window.addEventListener("DOMContentLoaded", async () => {
  setupIntro();
  setupRating();
  if (!TOKEN) { fail("This page needs an invitation link."); return; }
  try { await refresh(); } catch (e) { fail(e.message); }
});
