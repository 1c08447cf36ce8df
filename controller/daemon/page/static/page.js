// The vrfb-ems live page: polls the daemon's read-only JSON and draws today's curves as SVG.
// Plain JavaScript, no build step, no library. Every request has a deadline; a failed poll shows
// "offline" and the next one tries again.
"use strict";

const POLL_MS = 2000; // the state in force
const TODAY_MS = 30000; // today's curves (the server caches completed buckets)
const REQUEST_TIMEOUT_MS = 5000;
const SVG = "http://www.w3.org/2000/svg";
const token = new URLSearchParams(location.search).get("token");

let timezone = "UTC";
let lastDay = null;
let lastToday = 0;
let configVersion = null;
let today = null;
let latest = null;

const $ = (id) => document.getElementById(id);

async function api(path) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), REQUEST_TIMEOUT_MS);
  try {
    const headers = token ? { Authorization: "Bearer " + token } : {};
    const reply = await fetch(path, { headers, signal: ctl.signal, cache: "no-store" });
    const body = await reply.json();
    if (!reply.ok && reply.status !== 503) throw new Error(body.error || "HTTP " + reply.status);
    return body;
  } finally {
    clearTimeout(timer);
  }
}

// --- formatting -------------------------------------------------------------------------------------

function watts(x) {
  if (x === null || x === undefined) return "n/a";
  return Math.abs(x) >= 10000 ? (x / 1000).toFixed(1) + " kW" : Math.round(x) + " W";
}

function signedWatts(x) {
  if (x === null || x === undefined) return "n/a";
  return (x > 0 ? "+" : "") + watts(x);
}

function pct(x, digits = 1) {
  return x === null || x === undefined ? "n/a" : (100 * x).toFixed(digits) + " %";
}

function localTime(tUtc, withDate = false) {
  if (tUtc === null || tUtc === undefined) return "-";
  const opts = { timeZone: timezone, hour: "2-digit", minute: "2-digit", hour12: false };
  if (withDate) Object.assign(opts, { year: "numeric", month: "2-digit", day: "2-digit", second: "2-digit" });
  return new Intl.DateTimeFormat("sv-SE", opts).format(new Date(tUtc * 1000));
}

function duration(s) {
  const d = Math.floor(s / 86400), h = Math.floor((s % 86400) / 3600), m = Math.floor((s % 3600) / 60);
  return (d ? d + " d " : "") + (d || h ? h + " h " : "") + m + " min";
}

function setText(id, text) {
  const el = $(id);
  if (el.textContent !== text) el.textContent = text;
}

// --- the state in force ---------------------------------------------------------------------------------

function showNow(s) {
  latest = s;
  timezone = s.timezone || "UTC";
  setText("site", s.site);
  setText("strategy", s.strategy);
  setText("version", s.version);
  setText("period", s.period_s + " s");
  setText("uptime", duration(s.uptime_s));
  setText("cycles", String(s.cycles));
  setText("overruns", String(s.overruns));
  const health = s.health ? s.health.status : "unknown";
  const badge = $("health");
  badge.dataset.status = health;
  const parts = s.health && s.health.degraded ? Object.keys(s.health.degraded) : [];
  badge.textContent = parts.length ? health + ": " + parts.join(", ") : health;
  badge.title = parts.map((p) => p + ": " + s.health.degraded[p]).join("\n");
  const c = s.cycle;
  const soc = $("soc");
  if (c) {
    setText("clock", localTime(c.t_utc, true));
    soc.dataset.value = c.soc === null ? "" : String(c.soc);
    soc.dataset.tUtc = String(c.t_utc);
    setText("soc", pct(c.soc));
    setText("pv", watts(c.pv_w));
    setText("load", watts(c.load_w));
    setText("grid", signedWatts(c.grid_w));
    setText("grid-sub", c.grid_w === null ? "+ import / - export" : c.grid_w >= 0 ? "importing" : "exporting");
    setText("battery", signedWatts(c.battery_w));
    setText("battery-cmd", signedWatts(c.battery_cmd_w));
    setText("mode", c.mode || "n/a");
    setText("reason", c.reason || "n/a");
    setText("cycle-ms", c.cycle_ms === null ? "n/a" : c.cycle_ms.toFixed(1) + " ms");
    for (const [id, key] of [["pv", "pv_w"], ["load", "load_w"], ["grid", "grid_w"], ["battery", "battery_w"]]) {
      $(id).dataset.value = c[key] === null ? "" : String(c[key]);
    }
    $("mode").dataset.value = c.mode || "";
  }
  showDevices(s.devices);
  showForecast(s.forecast, s.strategy);
  showCost(s.cost);
  showPlan(s.plan);
  setText("updated", "updated " + new Date().toLocaleTimeString());
}

// Today's energy cost under the configured tariff (import cost - export revenue), the period in force.
function showCost(c) {
  const el = $("cost");
  if (!c) {
    setText("cost", "-");
    setText("cost-sub", "no tariff configured");
    el.dataset.value = "";
    return;
  }
  const money = (x) => (x === null || x === undefined ? "n/a" : x.toFixed(2) + " " + c.currency);
  setText("cost", money(c.total_eur));
  el.dataset.value = c.total_eur === undefined ? "" : String(c.total_eur);
  const price = c.import_price_now === null ? "" : " " + c.import_price_now.toFixed(4) + " " + c.currency + "/kWh";
  const now = c.period_now ? "now " + c.period_now + price : "no tariff period now";
  const saved = c.no_battery_eur === undefined ? "" : " · no battery " + money(c.no_battery_eur);
  setText("cost-sub", now + saved);
  $("cost-sub").title = c.tariff + (c.by_period ? "\n" + Object.entries(c.by_period)
    .map(([p, v]) => p + ": " + money(v)).join("\n") : "");
}

// scm-rr-plan: the plan in force (the next 48 h: planned SOC, SOC floor, import price, grid charge), or
// why there is none (the paper's rule meanwhile). Hidden under the other strategies.
function showPlan(p) {
  const panel = $("plan-panel");
  panel.hidden = !p;
  if (!p) return;
  const box = $("plan");
  box.dataset.inForce = String(p.in_force);
  setText("plan-made", p.made_utc ? "made " + localTime(p.made_utc, true) : "");
  const svg = $("chart-plan");
  if (!p.in_force) {
    box.replaceChildren();
    const div = document.createElement("div");
    div.className = "fallback";
    div.textContent = "no plan: " + p.reason + " (paper rule)";
    box.appendChild(div);
    svg.replaceChildren();
    svg.dataset.points = "0";
    return;
  }
  const fallback = p.forecast_fallback ? " (fallback: " + p.forecast_fallback + ")" : "";
  box.textContent = p.status + ", solve " + p.solve_ms + " ms, PV forecast " + p.forecast + fallback +
    ", grid charge " + p.grid_charge_kwh + " kWh planned, until " + localTime(p.horizon_end_utc, true);
  drawPlan(p.steps);
}

function drawPlan(d) {
  const svg = $("chart-plan");
  const n = d.t_utc.length;
  if (!n) return;
  const x0 = d.t_utc[0], x1 = d.t_utc[n - 1] + d.step_s;
  const f = frame(svg, x0, x1, 0, 100);
  const charging = [];
  d.t_utc.forEach((t, i) => { if (d.grid_charge_w[i] > 0) charging.push([t, t + d.step_s]); });
  spans(f, charging, "charging", 0, 3);
  axes(f, [0, 25, 50, 75, 100], (v) => v + " %");
  const ends = d.t_utc.map((t) => t + d.step_s);
  line(f, ends, d.soc.map((v) => 100 * v), "soc");
  line(f, d.t_utc, d.floor_soc.map((v) => 100 * v), "floor");
  const top = Math.max(...d.import_price, 0.01);
  const scale = (v) => (100 * v) / (1.1 * top); // the price on the SOC axis: 0 .. 110 % of its maximum
  line(f, d.t_utc, d.import_price.map(scale), "price");
  el(svg, "text", { x: f.W - f.m.r, y: f.m.t + 10, "text-anchor": "end" },
     "import price, max " + top.toFixed(4) + "/kWh");
  nowLine(f);
  svg.dataset.points = String(n);
}

function showDevices(devices) {
  const body = $("devices").querySelector("tbody");
  const rows = Object.entries(devices).map(([name, d]) => {
    const tr = document.createElement("tr");
    tr.dataset.device = name;
    const state = d.up ? (d.faults.length ? "untrusted" : "up") : "down";
    tr.dataset.state = state;
    const cells = [name, state, d.faults.join(", ") || "-", d.since_utc ? localTime(d.since_utc, true) : "-"];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      td.textContent = text;
      if (i === 1) td.className = state === "up" ? "up" : state === "down" ? "down" : "warn";
      tr.appendChild(td);
    });
    return tr;
  });
  body.replaceChildren(...rows);
}

function showForecast(f, strategy) {
  const box = $("forecast");
  box.replaceChildren();
  const line = (text, cls) => {
    const div = document.createElement("div");
    div.textContent = text;
    if (cls) div.className = cls;
    box.appendChild(div);
  };
  if (!f) {
    box.dataset.decided = "unknown";
    line("no cycle yet");
    return;
  }
  const span = localTime(f.window_utc[0]) + "–" + localTime(f.window_utc[1]);
  if (!f.decided) {
    box.dataset.decided = "no";
    const nights = strategy === "scm-rr-wf" || strategy === "scm-rr-plan"; // scm-rr-plan: when no plan
    line(nights ? "not decided yet" : "no night charging under " + strategy, "verdict");
    line("night of " + f.night + ", window " + span);
    return;
  }
  box.dataset.decided = "yes";
  box.dataset.charge = String(f.charge);
  box.dataset.fallback = String(f.fallback_used);
  line(f.charge ? "charge (cloudy)" : "no charge (clear)", "verdict");
  line("night of " + f.night + ", window " + span + ", for " + f.forecast_date);
  line("basis: " + f.basis + (f.id_weather_type === null ? "" : ", IPMA idWeatherType " + f.id_weather_type));
  if (f.fallback_used) line("fallback used: no valid forecast", "fallback");
  line(f.reason, "reason");
  if (f.decided_at) line("decided " + localTime(Date.parse(f.decided_at) / 1000, true), "reason");
}

async function loadConfig() {
  const c = await api("api/config");
  configVersion = c.config_version;
  setText("config-version", "(edit " + c.config_version + ")");
  $("config").textContent = JSON.stringify(c.config, null, 2);
}

// --- charts ----------------------------------------------------------------------------------------------

function el(parent, tag, attrs, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  parent.appendChild(node);
  return node;
}

function frame(svg, x0, x1, y0, y1) {
  const W = Math.max(svg.clientWidth, 300), H = Math.max(svg.clientHeight, 120);
  const m = { l: 52, r: 12, t: 10, b: 22 };
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  svg.replaceChildren();
  const X = (t) => m.l + ((t - x0) / (x1 - x0)) * (W - m.l - m.r);
  const Y = (v) => H - m.b - ((v - y0) / (y1 - y0)) * (H - m.t - m.b);
  return { svg, W, H, m, X, Y, x0, x1, y0, y1 };
}

function axes(f, yTicks, fmt) {
  for (const v of yTicks) {
    el(f.svg, "line", { class: "axis", x1: f.m.l, x2: f.W - f.m.r, y1: f.Y(v), y2: f.Y(v) });
    el(f.svg, "text", { x: f.m.l - 6, y: f.Y(v) + 4, "text-anchor": "end" }, fmt(v));
  }
  for (let t = f.x0; t <= f.x1 + 1; t += 3 * 3600) {
    el(f.svg, "text", { x: f.X(t), y: f.H - 6, "text-anchor": "middle" }, localTime(t));
  }
}

function line(f, t, ys, cls) {
  let points = [];
  const flush = () => {
    if (points.length) el(f.svg, "polyline", { class: cls, points: points.join(" ") });
    points = [];
  };
  ys.forEach((y, i) => {
    if (y === null || y === undefined) flush();
    else points.push(f.X(t[i]).toFixed(1) + "," + f.Y(y).toFixed(1));
  });
  flush();
}

function band(f, t, lo, hi, cls) {
  const top = [], bottom = [];
  t.forEach((ti, i) => {
    if (lo[i] === null || hi[i] === null) return;
    top.push(f.X(ti).toFixed(1) + "," + f.Y(hi[i]).toFixed(1));
    bottom.unshift(f.X(ti).toFixed(1) + "," + f.Y(lo[i]).toFixed(1));
  });
  if (top.length > 1) el(f.svg, "polygon", { class: cls, points: top.concat(bottom).join(" ") });
}

function spans(f, windows, cls, y0, y1) {
  for (const [a, b] of windows) {
    el(f.svg, "rect", { class: cls, x: f.X(a), width: Math.max(f.X(b) - f.X(a), 1), y: f.Y(y1),
                        height: Math.max(f.Y(y0) - f.Y(y1), 1) });
  }
}

function nowLine(f) {
  const t = latest && latest.cycle ? latest.cycle.t_utc : null;
  if (t !== null && t >= f.x0 && t <= f.x1) {
    el(f.svg, "line", { class: "now", x1: f.X(t), x2: f.X(t), y1: f.m.t, y2: f.H - f.m.b });
  }
}

function drawSoc(d) {
  const svg = $("chart-soc");
  const f = frame(svg, d.from_utc, d.to_utc, 0, 100);
  spans(f, d.night_windows, "night", 0, 100);
  const [lo, hi] = d.soc_window;
  spans(f, [[d.from_utc, d.to_utc]], "window", 100 * lo, 100 * hi);
  axes(f, [0, 25, 50, 75, 100], (v) => v + " %");
  if (d.soc_reserve !== null) {
    for (const v of [lo + d.soc_reserve, hi - d.soc_reserve]) {
      el(svg, "line", { class: "reserve", x1: f.m.l, x2: f.W - f.m.r, y1: f.Y(100 * v), y2: f.Y(100 * v) });
    }
  }
  const target = 100 * d.night_target_soc;
  for (const [a, b] of d.night_windows) {
    el(svg, "line", { class: "target", x1: f.X(a), x2: f.X(b), y1: f.Y(target), y2: f.Y(target) });
  }
  const charging = [];
  d.t.forEach((t, i) => { if (d.night_charge[i]) charging.push([t, t + d.bucket_s]); });
  spans(f, charging, "charging", 0, 3);
  line(f, d.t, d.soc.map((v) => (v === null ? null : 100 * v)), "soc");
  nowLine(f);
  svg.dataset.points = String(d.t.length);
}

function drawPower(d) {
  const svg = $("chart-power");
  const values = [].concat(d.pv_max, d.grid_min, d.grid_max, d.delivered).filter((v) => v !== null);
  const top = Math.max(1000, ...values) / 1000, bottom = Math.min(0, ...values) / 1000;
  const step = top - bottom > 8 ? 2 : 1;
  const y0 = Math.floor(bottom / step) * step, y1 = Math.ceil(top / step) * step + 0.6 * step;
  const f = frame(svg, d.from_utc, d.to_utc, y0, y1);
  spans(f, d.night_windows, "night", y0, y1);
  const ticks = [];
  for (let v = y0; v <= y1 - 0.5 * step; v += step) ticks.push(v);
  axes(f, ticks, (v) => v + " kW");
  el(svg, "line", { class: "zero", x1: f.m.l, x2: f.W - f.m.r, y1: f.Y(0), y2: f.Y(0) });
  const kw = (xs) => xs.map((v) => (v === null ? null : v / 1000));
  band(f, d.t, kw(d.pv_min), kw(d.pv_max), "pvband");
  line(f, d.t, kw(d.pv), "pv");
  line(f, d.t, kw(d.delivered), "delivered");
  line(f, d.t, kw(d.grid), "gridline");
  let pvRamps = 0, gridRamps = 0, gridSliding = 0;
  const w = Math.max(f.X(d.from_utc + d.bucket_s) - f.X(d.from_utc), 2);
  d.t.forEach((t, i) => {
    pvRamps += d.pv_ramps[i] || 0;
    gridRamps += d.grid_ramps[i] || 0;
    gridSliding += d.grid_sliding[i] || 0;
    if (d.pv_ramps[i]) el(svg, "rect", { class: "pvramp", x: f.X(t), y: f.m.t, width: w, height: 7 });
    if (d.grid_ramps[i]) el(svg, "rect", { class: "gridramp", x: f.X(t), y: f.m.t + 9, width: w, height: 7 });
    if (d.grid_sliding[i]) el(svg, "rect", { class: "gridsliding", x: f.X(t), y: f.m.t + 18, width: w, height: 7 });
  });
  nowLine(f);
  svg.dataset.points = String(d.t.length);
  svg.dataset.pvRamps = String(pvRamps);
  svg.dataset.gridRamps = String(gridRamps);
  svg.dataset.gridSliding = String(gridSliding);
  setText("ramp-counts", "today: " + pvRamps + " raw-PV ramp violations, " + gridRamps +
    " at the grid cycle to cycle, " + gridSliding + " at the grid over any 60 s (what a utility counts)");
}

function drawToday() {
  if (!today || !today.day) return;
  setText("today-day", today.day + " (" + today.timezone + ")" + (today.error ? " · " + today.error : ""));
  drawSoc(today);
  drawPower(today);
}

async function loadToday() {
  today = await api("api/today");
  lastToday = Date.now();
  drawToday();
}

// --- the loop ---------------------------------------------------------------------------------------

async function poll() {
  try {
    const s = await api("api/status");
    showNow(s);
    $("error").hidden = true;
    const day = s.cycle ? localTime(s.cycle.t_utc, true).slice(0, 10) : null;
    if (s.config_version !== configVersion) await loadConfig();
    if (day !== null && (day !== lastDay || Date.now() - lastToday >= TODAY_MS)) {
      lastDay = day;
      await loadToday();
    }
  } catch (err) {
    const badge = $("health");
    badge.dataset.status = "offline";
    badge.textContent = "offline";
    $("error").hidden = false;
    $("error").textContent = "cannot reach the daemon: " + err;
  } finally {
    setTimeout(poll, POLL_MS);
  }
}

window.addEventListener("resize", drawToday);
poll();
