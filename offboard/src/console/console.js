// gta operator console: plain JavaScript, no framework. The token lives in sessionStorage;
// every API call sends it as a bearer token, the live stream as ?token= (EventSource cannot
// set headers). A 401 anywhere goes back to the login form with the server's message.
'use strict';

const STALE_MS = 3000;
const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem('gta-token') || '';
let robot = '';
let source = null;
let lastMessage = 0;
let lastStep = null;
let lastEpisodeId = null;
let lastUplink = null;
let loading = false;

function showLogin(message) {
  token = '';
  sessionStorage.removeItem('gta-token');
  if (source) { source.close(); source = null; }
  $('app').hidden = true;
  $('login').hidden = false;
  $('login-msg').textContent = message || '';
  $('login-msg').className = message ? 'msg bad' : 'msg';
}

class Unauthorized extends Error {}

async function api(method, path, body) {
  const opts = { method, headers: { Authorization: 'Bearer ' + token } };
  if (body !== undefined) {
    opts.headers['Content-Type'] = 'application/json';
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(path, opts);
  let data = null;
  const type = r.headers.get('content-type') || '';
  if (type.startsWith('application/json')) data = await r.json();
  if (r.status === 401) {
    showLogin('Refused: ' + ((data && data.error) || 'the token is not valid'));
    throw new Unauthorized();
  }
  return { status: r.status, ok: r.ok, data };
}

async function login(candidate) {
  token = candidate;
  try {
    const r = await api('GET', '/api/robots');
    if (!r.ok) { showLogin('Error ' + r.status); return; }
    sessionStorage.setItem('gta-token', token);
    $('login').hidden = true;
    $('app').hidden = false;
    fillRobots(r.data.robots);
    route();
  } catch (e) {
    if (!(e instanceof Unauthorized)) showLogin('Cannot reach the server: ' + e);
  }
}

function fillRobots(robots) {
  const sel = $('robot');
  const ids = robots.map((r) => r.robot_id);
  if (ids.join() !== [...sel.options].map((o) => o.value).join()) {
    sel.innerHTML = '';
    for (const id of ids) sel.add(new Option(id, id));
  }
  if (!ids.includes(robot)) {
    robot = ids[0] || '';
    sel.value = robot;
    connect();
  }
}

async function refreshRobots() {
  if (!token) return;
  try {
    const r = await api('GET', '/api/robots');
    if (r.ok) fillRobots(r.data.robots);
  } catch (e) { /* shown by api() or by the stale marker */ }
}

// --- the live stream ---------------------------------------------------------------------

function connect() {
  if (source) { source.close(); source = null; }
  if (!robot || !token) return;
  const url = '/api/robots/' + encodeURIComponent(robot) + '/events?token=' + encodeURIComponent(token);
  const s = new EventSource(url);
  source = s;
  s.addEventListener('state', (e) => { lastMessage = Date.now(); render(JSON.parse(e.data)); });
  s.addEventListener('heartbeat', () => { lastMessage = Date.now(); });
  s.addEventListener('fault', () => { lastMessage = Date.now(); });
  s.onerror = () => {
    if (s.readyState === EventSource.CLOSED && source === s) {
      // The server refused the stream (401, 404) or went away: ask again in a second;
      // api() sends a 401 back to the login form.
      source = null;
      setTimeout(() => { refreshRobots().then(() => { if (!source && token) connect(); }); }, 1000);
    }
  };
}

function tickStale() {
  const el = $('conn');
  const age = Date.now() - lastMessage;
  if (lastMessage && age <= STALE_MS) {
    el.textContent = 'live';
    el.className = 'conn live';
  } else {
    el.textContent = lastMessage ? 'STALE: no update for ' + (age / 1000).toFixed(0) + ' s' : 'connecting…';
    el.className = 'conn stale';
  }
}

function fmt(v, digits) { return v === null || v === undefined ? '–' : Number(v).toFixed(digits); }

function render(s) {
  $('st-mode').textContent = s.mode ? s.mode + (s.mode_text ? ' (' + s.mode_text + ')' : '') : '–';
  $('st-armed').textContent = s.armed === null || s.armed === undefined ? '–' : (s.armed ? 'armed' : 'disarmed');
  $('st-battery').textContent = s.battery ? fmt(s.battery.percent, 0) + ' % · ' + fmt(s.battery.voltage_v, 1) + ' V' : '–';
  const l = s.link || {};
  $('st-link').textContent = (l.connected ? 'connected' : 'DISCONNECTED') +
    (l.rtt_ms !== undefined ? ' · rtt ' + fmt(l.rtt_ms, 1) + ' ms' : '') +
    (l.reconnects ? ' · ' + l.reconnects + ' reconnects' : '');
  $('st-link').className = l.connected ? '' : 'msg bad';
  const m = s.map || {};
  $('st-map').textContent = (m.blocks ?? '–') + ' blocks · v' + (m.version ?? '–') +
    (m.hash_matches === false ? ' · hash MISMATCH' : '') + ' · ' + (m.keyframes ?? 0) + ' keyframes';
  const now = Date.now();
  let rate = '';
  if (lastUplink && now > lastUplink.t) {
    rate = ' · ' + fmt(((l.uplink_bytes - lastUplink.b) / 1024) / ((now - lastUplink.t) / 1000), 1) + ' KiB/s';
  }
  if (!lastUplink || now - lastUplink.t > 2000) lastUplink = { t: now, b: l.uplink_bytes || 0 };
  $('st-uplink').textContent = (l.uplink_bytes ?? 0) + ' B' + rate;
  $('st-pose').textContent = s.pose ? fmt(s.pose.x_m, 2) + ', ' + fmt(s.pose.y_m, 2) + ', ' + fmt(s.pose.z_m, 2) + ' m · yaw ' + fmt(s.pose.yaw_rad, 2) : '–';
  const e = s.episode;
  $('st-episode').textContent = e ? '#' + e.episode_id + ' ' + e.status + ' · step ' + e.step + (e.reason ? ' · ' + e.reason : '') : 'none';
  $('st-episode').dataset.status = e ? e.status : '';
  renderChecklist(e ? e.checklist : []);
  $('thought').textContent = e && e.last_thought ? e.last_thought : '';
  $('action').textContent = e ? [e.last_action, e.last_outcome].filter(Boolean).join(' → ') : '';
  renderAlerts(s.alerts || []);
  // A new step (or a BEV that could not be loaded yet): the images and the step history.
  if (e && !loading && (e.step !== lastStep || e.episode_id !== lastEpisodeId)) {
    loading = true;
    loadStep(e.step, e.episode_id).finally(() => { loading = false; });
  }
}

function renderChecklist(items) {
  const ul = $('checklist');
  ul.innerHTML = '';
  for (const item of items || []) {
    const li = document.createElement('li');
    const done = /^\s*\[[xX✔]\]/.test(item);
    li.className = done ? 'done' : 'todo';
    li.textContent = item.replace(/^\s*\[[ xX✔]?\]\s*/, '');
    ul.appendChild(li);
  }
}

function renderAlerts(alerts) {
  const ul = $('alerts');
  ul.innerHTML = '';
  for (const a of alerts.slice().reverse()) {
    const li = document.createElement('li');
    li.className = 'sev-' + a.severity;
    li.dataset.kind = a.kind;
    li.textContent = a.severity.toUpperCase() + ' · ' + a.kind + ': ' + a.text;
    ul.appendChild(li);
  }
}

// Images need the bearer header, so they are fetched and shown as object URLs.
async function loadImage(img, path) {
  try {
    const r = await fetch(path, { headers: { Authorization: 'Bearer ' + token } });
    if (r.status === 401) { showLogin('Refused: the token is not valid'); return false; }
    if (!r.ok) return false;
    const url = URL.createObjectURL(await r.blob());
    if (img.src.startsWith('blob:')) URL.revokeObjectURL(img.src);
    img.src = url;
    return true;
  } catch (e) { return false; }
}

async function loadStep(step, episodeId) {
  const base = '/api/robots/' + encodeURIComponent(robot);
  if (await loadImage($('bev'), base + '/bev.png?step=' + step)) {
    // Only a BEV that arrived counts; otherwise the next state tries again.
    lastStep = step;
    lastEpisodeId = episodeId;
    $('bev').dataset.step = String(step);
    $('bev-step').textContent = 'step ' + step;
  }
  let r;
  try { r = await api('GET', base + '/episode'); } catch (e) { return; }
  if (!r.ok) return;
  const ep = r.data;
  renderSteps(ep.steps || []);
  const last = (ep.steps || []).slice().reverse().find((s) => (s.exchanges || []).some((x) => (x.images || []).length));
  if (last) {
    for (let i = 0; i < 4; i++) {
      loadImage($('view-' + i), base + '/episode/steps/' + last.step + '/view_' + i + '.png');
    }
  }
}

function renderSteps(steps) {
  const body = $('steps').querySelector('tbody');
  body.innerHTML = '';
  for (const s of steps.slice().reverse()) {
    const tr = document.createElement('tr');
    for (const v of [s.step, (s.position_m || []).map((x) => x.toFixed(2)).join(', '), s.action || '', s.outcome || '', s.thought || '']) {
      const td = document.createElement('td');
      td.textContent = String(v);
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
}

// --- controls ----------------------------------------------------------------------------

function confirmDialog(text) {
  return new Promise((resolve) => {
    $('confirm-text').textContent = text;
    $('confirm').hidden = false;
    const done = (v) => { $('confirm').hidden = true; $('confirm-yes').onclick = null; $('confirm-no').onclick = null; resolve(v); };
    $('confirm-yes').onclick = () => done(true);
    $('confirm-no').onclick = () => done(false);
  });
}

function showAck(what, r) {
  const el = $('ack');
  const d = r.data || {};
  if (d.ack) {
    el.textContent = what + ': ' + (d.ack.accepted ? 'ACCEPTED' : 'REFUSED (' + d.ack.reason + (d.ack.reason_text ? ': ' + d.ack.reason_text : '') + ')') + ' · command ' + d.command_id;
    el.className = d.ack.accepted ? 'msg good' : 'msg bad';
  } else if (r.ok) {
    el.textContent = what + ': OK · episode #' + d.episode_id + ' ' + d.status;
    el.className = 'msg good';
  } else {
    el.textContent = what + ': REFUSED (' + r.status + ') ' + (d.error || '');
    el.className = 'msg bad';
  }
  el.dataset.result = r.ok && (!d.ack || d.ack.accepted) ? 'ok' : 'refused';
}

async function control(button, what, method, path, body) {
  if (button.dataset.confirm && !(await confirmDialog(button.dataset.confirm))) {
    $('ack').textContent = what + ': cancelled';
    $('ack').className = 'msg';
    return;
  }
  $('ack').textContent = what + ': sent…';
  $('ack').className = 'msg';
  try {
    showAck(what, await api(method, '/api/robots/' + encodeURIComponent(robot) + path, body));
  } catch (e) {
    if (!(e instanceof Unauthorized)) { $('ack').textContent = what + ': ' + e; $('ack').className = 'msg bad'; }
  }
}

function startBody() {
  const body = { instruction: $('instruction').value.trim() };
  const oracle = $('oracle').value.trim();
  if (oracle) body.oracle = JSON.parse(oracle);
  return body;
}

// --- past episodes -----------------------------------------------------------------------

async function loadEpisodes() {
  const body = $('episode-list').querySelector('tbody');
  body.innerHTML = '';
  if (!robot) return;
  let r;
  try { r = await api('GET', '/api/robots/' + encodeURIComponent(robot) + '/episode'); } catch (e) { return; }
  if (!r.ok) {
    body.innerHTML = '<tr><td colspan="7" class="muted">no episode yet</td></tr>';
    return;
  }
  const ep = r.data;
  const tr = document.createElement('tr');
  const dur = ep.ended_ns && ep.started_ns ? ((ep.ended_ns - ep.started_ns) / 1e9).toFixed(1) + ' s' : 'running';
  const usage = ep.usage ? (ep.usage.prompt_tokens + ep.usage.completion_tokens) : '–';
  for (const v of [ep.episode_id, ep.instruction, ep.brain, ep.status + (ep.reason ? ' (' + ep.reason + ')' : ''), ep.step, dur, usage]) {
    const td = document.createElement('td');
    td.textContent = String(v);
    tr.appendChild(td);
  }
  tr.onclick = () => showEpisode(ep);
  body.appendChild(tr);
  showEpisode(ep);
}

// The server's trajectory picture (the final map, the path, the waypoints); the canvas sketch
// stays when there is none (no map yet, or the robot has gone).
async function showTrajectoryPicture() {
  const img = $('trajectory-picture');
  try {
    const r = await fetch('/api/robots/' + encodeURIComponent(robot) + '/episode/trajectory.png', {
      method: 'POST', headers: { Authorization: 'Bearer ' + token, 'Content-Type': 'application/json' }, body: '{}',
    });
    if (!r.ok) { img.hidden = true; return; }
    if (img.src) URL.revokeObjectURL(img.src);
    img.src = URL.createObjectURL(await r.blob());
    img.hidden = false;
    $('trajectory').hidden = true;
  } catch (e) {
    img.hidden = true;
  }
}

function showEpisode(ep) {
  $('ed-id').textContent = '#' + ep.episode_id + ': ' + ep.instruction;
  const c = $('trajectory');
  const g = c.getContext('2d');
  g.fillStyle = '#000';
  g.fillRect(0, 0, c.width, c.height);
  const pts = ep.trajectory_m || [];
  if (pts.length) {
    const xs = pts.map((p) => p[0]);
    const ys = pts.map((p) => p[1]);
    const x0 = Math.min(...xs); const y0 = Math.min(...ys);
    const span = Math.max(Math.max(...xs) - x0, Math.max(...ys) - y0, 1);
    const sc = (c.width - 20) / span;
    g.strokeStyle = '#3fb950';
    g.lineWidth = 2;
    g.beginPath();
    pts.forEach((p, i) => {
      const x = 10 + (p[0] - x0) * sc; const y = c.height - 10 - (p[1] - y0) * sc;
      if (i) g.lineTo(x, y); else g.moveTo(x, y);
    });
    g.stroke();
  }
  showTrajectoryPicture();
  const t = $('transcript');
  t.innerHTML = '';
  for (const s of ep.steps || []) {
    const d = document.createElement('div');
    d.className = 'step pre';
    d.textContent = 'step ' + s.step + ' · ' + (s.action || '') + ' → ' + (s.outcome || '') + '\n' + (s.thought || '') +
      ((s.checklist || []).length ? '\n' + s.checklist.join('\n') : '');
    t.appendChild(d);
  }
}

// --- wiring ------------------------------------------------------------------------------

function route() {
  const page = location.hash === '#episodes' ? 'episodes' : 'live';
  $('live').hidden = page !== 'live';
  $('episodes').hidden = page !== 'episodes';
  if (page === 'episodes') loadEpisodes();
}

$('login-form').addEventListener('submit', (e) => { e.preventDefault(); login($('token').value.trim()); });
$('logout').onclick = () => showLogin('Logged out.');
$('robot').onchange = () => { robot = $('robot').value; lastStep = null; connect(); route(); };
$('start').onclick = () => {
  let body;
  try { body = startBody(); } catch (e) { $('ack').textContent = 'Start: the oracle block is not JSON: ' + e; $('ack').className = 'msg bad'; return; }
  control($('start'), 'Start', 'POST', '/episode', body);
};
$('pause').onclick = () => control($('pause'), 'Pause', 'POST', '/episode/pause');
$('resume').onclick = () => control($('resume'), 'Resume', 'POST', '/episode/resume');
$('stop').onclick = () => control($('stop'), 'Stop', 'POST', '/episode/stop');
$('hold').onclick = () => control($('hold'), 'Hold', 'POST', '/hold');
$('land').onclick = () => control($('land'), 'Land', 'POST', '/land');
$('estop').onclick = () => control($('estop'), 'E-STOP', 'POST', '/estop');
window.addEventListener('hashchange', route);
setInterval(tickStale, 250);
setInterval(refreshRobots, 5000);
if (token) login(token); else showLogin('');
