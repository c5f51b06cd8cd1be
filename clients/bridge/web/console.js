// hiprehab operator console (docs/BRIDGE.md §5). Plain browser JavaScript, no library, no build
// step: the live frames of /api/live, the control routes with the operator's token, and the
// dead-man heartbeat every 250 ms while a token is in use.
'use strict';

const TOKEN_KEY = 'hiprehab-operator-token';
const HEARTBEAT_MS = 250;
const HISTORY_S = 10;
const STALE_MS = 1000;
const RENDER_MS = 100;
const AXES = ['α', 'β', 'γ'];
const COLORS = ['#2563eb', '#dc2626', '#16a34a'];

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem(TOKEN_KEY) || '';
let heartbeatRefused = false;
let lastTelemetryAt = 0;
let rateHz = 50;
const history = { wake: [], motors: {}, legs: {} };

function fmt(x, digits) {
  if (x === null || x === undefined || !Number.isFinite(x)) return '—';
  // no "-0.00" for a value that rounds to zero
  return (Math.abs(x) < 0.5 * 10 ** -digits ? 0 : x).toFixed(digits);
}

function push(series, t, v) {
  series.push([t, v]);
  const keep = Math.max(50, Math.round(HISTORY_S * rateHz * 1.2));
  if (series.length > keep) series.splice(0, series.length - keep);
}

// One small line plot: every line is {data: [[t, v]], color, dash}; the y range fits the data.
function plot(canvas, lines, unit) {
  const ctx = canvas.getContext('2d');
  const w = canvas.width, h = canvas.height, padL = 44, padB = 4;
  ctx.clearRect(0, 0, w, h);
  const now = performance.now() / 1000;
  let lo = Infinity, hi = -Infinity;
  for (const l of lines) for (const [, v] of l.data) if (Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return;
  if (hi - lo < 1e-3) { lo -= 0.5; hi += 0.5; }
  const m = (hi - lo) * 0.1; lo -= m; hi += m;
  const x = (t) => padL + (w - padL) * (1 - (now - t) / HISTORY_S);
  const y = (v) => (h - padB) - (h - 2 * padB) * (v - lo) / (hi - lo);
  ctx.strokeStyle = '#e5e7eb'; ctx.fillStyle = '#6b7280'; ctx.font = '10px sans-serif'; ctx.lineWidth = 1;
  for (const v of [lo + m, (lo + hi) / 2, hi - m]) {
    ctx.beginPath(); ctx.moveTo(padL, y(v)); ctx.lineTo(w, y(v)); ctx.stroke();
    ctx.fillText(fmt(v, Math.abs(hi - lo) < 5 ? 2 : 1) + unit, 2, y(v) + 3);
  }
  for (const l of lines) {
    ctx.strokeStyle = l.color; ctx.lineWidth = 1.5; ctx.setLineDash(l.dash ? [5, 4] : []);
    ctx.beginPath();
    let first = true;
    for (const [t, v] of l.data) {
      if (!Number.isFinite(v) || now - t > HISTORY_S) { first = true; continue; }
      if (first) ctx.moveTo(x(t), y(v)); else ctx.lineTo(x(t), y(v));
      first = false;
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
}

function card(parent, id, title, legend) {
  let el = document.getElementById(id);
  if (el) return el;
  el = document.createElement('div');
  el.className = 'card'; el.id = id;
  el.innerHTML = `<h3>${title}</h3><table class="numbers"></table><canvas class="plot" width="440" height="110"></canvas><div class="legend">${legend}</div>`;
  parent.appendChild(el);
  return el;
}

// Every frame goes into the plots' history; the page is drawn at most every RENDER_MS (a busy
// browser keeps its heartbeat going).
function record(t, period) {
  const now = performance.now() / 1000;
  lastTelemetryAt = performance.now();
  push(history.wake, now, period ? period.wake_latency_max_us : t.timing.wake_latency_us);
  for (const m of t.motors) {
    const hs = history.motors[m.name] || (history.motors[m.name] = { ref: [], meas: [], u: [], uu: [], i: [], ilim: [], nilim: [] });
    push(hs.ref, now, m.ref_deg); push(hs.meas, now, m.meas_deg);
    push(hs.u, now, m.u_v); push(hs.uu, now, m.u_unsat_v);
    push(hs.i, now, m.current_a); push(hs.ilim, now, m.current_limit_a); push(hs.nilim, now, -m.current_limit_a);
  }
  for (const l of t.legs) {
    const hs = history.legs[l.name] || (history.legs[l.name] = { ref: [[], [], []], meas: [[], [], []] });
    for (let i = 0; i < 3; i++) { push(hs.ref[i], now, l.pose_ref_deg[i]); push(hs.meas[i], now, l.pose_meas_deg[i]); }
  }
}

function render(t, period) {
  $('state').textContent = t.state;
  $('state-box').className = 'state s-' + t.state;
  $('faults').textContent = t.faults.length ? t.faults.join(', ') : 'none';
  $('faults').className = t.faults.length ? 'active' : '';
  $('warnings').textContent = t.warnings.length ? t.warnings.join(', ') : 'none';
  $('cycle').textContent = t.cycle;
  // 0 means the drives do not report it (the MCU link, CiA 402 drives): docs/SHM.md
  $('supply').textContent = t.supply_voltage_v > 0 ? fmt(t.supply_voltage_v, 1) + ' V' : 'not reported';
  const tm = t.timing;
  $('t-wake').textContent = fmt(tm.wake_latency_us, 1);
  $('t-wake-max').textContent = fmt(period ? period.wake_latency_max_us : null, 1);
  $('t-compute').textContent = fmt(tm.compute_us, 1);
  $('t-rtt').textContent = fmt(tm.round_trip_us, 1);
  $('t-fb').textContent = fmt(tm.feedback_age_us, 1);
  $('t-sp').textContent = fmt(tm.setpoint_age_ms, 1);
  $('t-miss').textContent = t.counters.deadline_misses;
  $('t-rej').textContent = t.counters.rejected_setpoints;
  plot($('plot-wake'), [{ data: history.wake, color: '#7c3aed' }], 'µs');

  for (const m of t.motors) {
    const el = card($('motor-cards'), 'motor-' + m.name, m.name,
      '<i class="k-meas"></i>measured <i class="k-ref"></i>reference (dashed)');
    el.querySelector('table').innerHTML =
      `<tr><th>ref</th><td>${fmt(m.ref_deg, 2)}</td><td class="unit">°</td><th>meas</th><td>${fmt(m.meas_deg, 2)}</td><td class="unit">°</td></tr>` +
      `<tr><th>error</th><td>${fmt(m.e_deg, 3)}</td><td class="unit">°</td><th>u</th><td>${fmt(m.u_v, 2)}</td><td class="unit">V</td></tr>` +
      `<tr><th>current</th><td>${fmt(m.current_a, 2)}</td><td class="unit">A</td><th>faults</th><td colspan="2">${m.faults.length ? m.faults.join(', ') : 'none'}</td></tr>`;
    const hs = history.motors[m.name];
    // the reference drawn last, dashed, so it shows where it covers the measured angle
    plot(el.querySelector('canvas'), [{ data: hs.meas, color: '#2563eb' }, { data: hs.ref, color: '#111827', dash: true }], '°');
    // the command signal, judged as a control engineer judges it: u as sent against the
    // controller's unsaturated output (they part where it saturates), the current against the
    // limit the daemon allows now
    if (!el.querySelector('.plot-u')) {
      el.insertAdjacentHTML('beforeend',
        '<canvas class="plot plot-u" width="440" height="70"></canvas><div class="legend"><i class="k-u"></i>u sent <i class="k-ref"></i>u unsaturated (dashed)</div>' +
        '<canvas class="plot plot-i" width="440" height="70"></canvas><div class="legend"><i class="k-i"></i>current <i class="k-lim"></i>± allowed (dashed)</div>');
    }
    plot(el.querySelector('.plot-u'), [{ data: hs.u, color: '#dc2626' }, { data: hs.uu, color: '#111827', dash: true }], 'V');
    plot(el.querySelector('.plot-i'), [{ data: hs.i, color: '#059669' }, { data: hs.ilim, color: '#9ca3af', dash: true }, { data: hs.nilim, color: '#9ca3af', dash: true }], 'A');
  }
  for (const l of t.legs) {
    const legend = AXES.map((a, i) => `<i class="k-axis${i}"></i>${a}`).join('');
    const el = card($('leg-cards'), 'leg-' + l.name, l.name + ' leg', legend + ' · black dashed: reference');
    el.querySelector('table').innerHTML = '<tr><th></th><th>ref °</th><th>meas °</th><th>error °</th></tr>' +
      AXES.map((a, i) => `<tr><th>${a}</th><td>${fmt(l.pose_ref_deg[i], 2)}</td><td>${fmt(l.pose_meas_deg[i], 2)}</td><td>${fmt(l.pose_err_deg[i], 3)}</td></tr>`).join('');
    const hs = history.legs[l.name];
    const lines = [];
    for (let i = 0; i < 3; i++) lines.push({ data: hs.meas[i], color: COLORS[i] });
    for (let i = 0; i < 3; i++) lines.push({ data: hs.ref[i], color: '#111827', dash: true });
    plot(el.querySelector('canvas'), lines, '°');
  }
}

function showConsole(c) {
  rateHz = c.rate_hz || rateHz;
  const d = c.deadman;
  const dm = $('deadman');
  let text = `dead-man: ${d.armed ? 'ARMED by ' + d.armed_by + ' (heartbeat every ' + HEARTBEAT_MS + ' ms, timeout ' + d.timeout_ms + ' ms)' : 'not armed'}`;
  if (d.heartbeat_age_ms !== null) text += ` · last heartbeat ${d.heartbeat_age_ms} ms ago`;
  if (d.last_trip) text += ` · TRIPPED ${d.trips}×, last: ${d.last_trip}`;
  dm.textContent = text;
  dm.className = 'small ' + (d.last_trip ? 'tripped' : 'muted');
  const s = c.session;
  if (s) {
    $('session-status').textContent = s.running
      ? `session ${s.name} running (planner pid ${s.pid})`
      : `session ${s.name} ended: ${s.exit}`;
    $('session-output').textContent = s.output.join('\n');
  }
  if (!c.token_configured) {
    $('auth').textContent = 'view only: this bridge has no operator token configured';
    $('auth').className = 'bad';
  }
}

let lastRender = 0;
function onFrame(f) {
  if (f.telemetry) record(f.telemetry, f.period);
  const now = performance.now();
  if (now - lastRender < RENDER_MS) return;
  lastRender = now;
  if (f.telemetry) render(f.telemetry, f.period);
  if (f.console) showConsole(f.console);
}

function staleCheck() {
  if (performance.now() - lastTelemetryAt > STALE_MS) {
    $('state').textContent = 'no telemetry';
    $('state-box').className = 'state s-none';
  }
}

function connect() {
  const url = (location.protocol === 'https:' ? 'wss://' : 'ws://') + location.host + '/api/live';
  const ws = new WebSocket(url);
  ws.onopen = () => { $('link').textContent = 'live'; };
  ws.onmessage = (e) => { try { onFrame(JSON.parse(e.data)); } catch (err) { console.error(err); } };
  ws.onclose = () => {
    $('link').textContent = 'disconnected: reconnecting…';
    setTimeout(connect, 1000);
  };
}

function authHeaders() {
  return token ? { Authorization: 'Bearer ' + token } : {};
}

async function post(path, body) {
  const headers = authHeaders();
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  const r = await fetch(path, { method: 'POST', headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let answer;
  try { answer = await r.json(); } catch (e) { answer = { accepted: false, message: `HTTP ${r.status}` }; }
  return { status: r.status, answer };
}

function showAnswer(what, status, a) {
  const el = $('answer');
  const ok = a.accepted === true;
  let text = `${what}: ${ok ? 'accepted' : 'REFUSED'}`;
  if (a.state) text += ` — state ${a.state}`;
  if (a.faults && a.faults.length) text += `, faults ${a.faults.join(', ')}`;
  if (!ok && a.error) text += ` — ${a.error}`;
  // the daemon's message, unless it only repeats the state
  if (a.message && a.message !== `state ${a.state}`) text += `: ${a.message}`;
  if (a.direct) text += ` (${a.direct})`;
  if (status === 401 || status === 403) setAuth('refused', a.message);
  el.textContent = text;
  el.className = 'answer ' + (ok ? 'ok' : 'refused');
}

async function command(path, what, body) {
  try {
    const { status, answer } = await post(path, body);
    showAnswer(what, status, answer);
  } catch (e) {
    showAnswer(what, 0, { accepted: false, message: 'the bridge did not answer: ' + e });
  }
}

// 'operator' (the token works), 'refused' (the bridge refused it: no more heartbeats until
// another token is used) or 'pending'.
function setAuth(how, message) {
  const el = $('auth');
  heartbeatRefused = how === 'refused';
  if (how === 'operator') { el.textContent = 'operator'; el.className = 'ok'; }
  else { el.textContent = message || 'view only'; el.className = how === 'refused' ? 'bad' : 'muted'; }
}

async function heartbeat() {
  if (!token || heartbeatRefused) return;
  try {
    const { status, answer } = await post('/api/heartbeat');
    if (status === 200) { setAuth('operator'); showConsole({ deadman: answer, session: null, token_configured: true }); }
    else setAuth('refused', answer.message);
  } catch (e) {
    $('auth').textContent = 'heartbeat failed: ' + e; $('auth').className = 'bad';
  }
}

async function loadSessions() {
  try {
    const r = await (await fetch('/api/sessions')).json();
    const sel = $('session-select');
    sel.innerHTML = '';
    for (const n of r.sessions) { const o = document.createElement('option'); o.value = o.textContent = n; sel.appendChild(o); }
    if (!r.sessions.length) { const o = document.createElement('option'); o.textContent = r.message || 'no sessions'; o.disabled = true; sel.appendChild(o); }
  } catch (e) { /* the list stays empty; the live link shows the bridge's state */ }
}

function useToken(t) {
  token = t;
  if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
  setAuth('pending', t ? 'checking token…' : 'view only');
  heartbeat();
}

window.addEventListener('DOMContentLoaded', () => {
  $('token').value = token;
  $('btn-token').onclick = () => useToken($('token').value.trim());
  $('token').addEventListener('keydown', (e) => { if (e.key === 'Enter') useToken($('token').value.trim()); });
  $('btn-forget').onclick = () => { $('token').value = ''; useToken(''); };
  $('btn-enable').onclick = () => command('/api/enable', 'enable');
  $('btn-disable').onclick = () => command('/api/disable', 'disable');
  $('btn-reset').onclick = () => command('/api/reset', 'reset');
  $('btn-estop').onclick = () => command('/api/estop', 'E-STOP');
  $('btn-start').onclick = () => command('/api/session/start', 'session start', { session: $('session-select').value });
  $('btn-stop').onclick = () => command('/api/session/stop', 'session stop');
  if (token) useToken(token);
  loadSessions();
  connect();
  setInterval(heartbeat, HEARTBEAT_MS);
  setInterval(staleCheck, 250);
});
