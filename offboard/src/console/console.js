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

let shownEpisode = null;

function cell(tr, v) {
  const td = document.createElement('td');
  td.textContent = v === null || v === undefined ? '–' : String(v);
  tr.appendChild(td);
  return td;
}

function metricsText(m) {
  if (!m) return '–';
  return Object.entries(m).map(([k, v]) => k + ' ' + Number(v).toFixed(2)).join(' · ');
}

async function loadEpisodes() {
  const body = $('episode-list').querySelector('tbody');
  let r;
  try { r = await api('GET', '/api/episodes'); } catch (e) { return; }
  body.innerHTML = '';
  if (!r.ok || !r.data.episodes.length) {
    body.innerHTML = '<tr><td colspan="10" class="muted">no episode yet</td></tr>';
    return;
  }
  const eps = r.data.episodes;
  $('episode-note').textContent = 'The episodes this server has run, every robot, newest first (the last ' +
    r.data.kept_per_robot + ' per robot are kept' + (r.data.dropped ? '; ' + r.data.dropped + ' older ones dropped' : '') + ').';
  for (const ep of eps) {
    const tr = document.createElement('tr');
    tr.dataset.episodeId = String(ep.episode_id);
    const running = !ep.ended_ns;
    for (const v of [ep.episode_id, ep.robot_id, ep.instruction, ep.status + (ep.reason ? ' (' + ep.reason + ')' : ''), ep.steps,
      fmt(ep.duration_s, 1) + ' s' + (running ? ' (running)' : ''), fmt(ep.path_length_m, 2) + ' m', ep.tokens,
      ep.cost_usd === null ? '–' : '$' + fmt(ep.cost_usd, 4), metricsText(ep.metrics)]) cell(tr, v);
    tr.onclick = () => showEpisode(ep.episode_id);
    body.appendChild(tr);
  }
  const keep = eps.some((e) => e.episode_id === shownEpisode) ? shownEpisode : eps[0].episode_id;
  showEpisode(keep);
}

// The server's trajectory picture (the map at the episode's end, the path, the waypoints); the
// canvas sketch stays when there is none (no map yet, or the robot has gone).
async function showTrajectoryPicture(id) {
  const img = $('trajectory-picture');
  const ok = await loadImage(img, '/api/episodes/' + id + '/trajectory.png');
  if (shownEpisode !== id) return;
  img.hidden = !ok;
  $('trajectory').hidden = ok;
}

function drawSketch(pts) {
  const c = $('trajectory');
  const g = c.getContext('2d');
  g.fillStyle = '#000';
  g.fillRect(0, 0, c.width, c.height);
  if (!pts.length) return;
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

function fillDl(dl, rows) {
  dl.innerHTML = '';
  for (const [k, v] of rows) {
    const dt = document.createElement('dt'); dt.textContent = k; dl.appendChild(dt);
    const dd = document.createElement('dd'); dd.textContent = v; dd.dataset.key = k; dl.appendChild(dd);
  }
}

async function showEpisode(id) {
  shownEpisode = id;
  for (const tr of $('episode-list').querySelectorAll('tbody tr')) tr.classList.toggle('selected', tr.dataset.episodeId === String(id));
  let r;
  try { r = await api('GET', '/api/episodes/' + id); } catch (e) { return; }
  if (!r.ok || shownEpisode !== id) return;
  const ep = r.data;
  $('ed-id').textContent = '#' + ep.episode_id + ' (' + ep.robot_id + '): ' + ep.instruction;
  const usage = ep.usage || { prompt_tokens: 0, completion_tokens: 0 };
  fillDl($('episode-facts'), [
    ['status', ep.status + (ep.reason ? ' (' + ep.reason + ')' : '')],
    ['brain', ep.brain],
    ['steps', String(ep.step)],
    ['duration', fmt(ep.duration_s, 1) + ' s' + (ep.ended_ns ? '' : ' (running)')],
    ['path length', fmt(ep.path_length_m, 2) + ' m'],
    ['tokens', usage.prompt_tokens + ' prompt + ' + usage.completion_tokens + ' completion'],
    ['cost', ep.cost_usd === null ? '– (no price)' : '$' + fmt(ep.cost_usd, 4)],
    ['started', new Date(ep.started_ns / 1e6).toISOString()],
    ['ended', ep.ended_ns ? new Date(ep.ended_ns / 1e6).toISOString() : '–'],
  ]);
  const m = ep.metrics;
  fillDl($('episode-metrics'), m ? Object.entries(m).map(([k, v]) => [k, Number.isInteger(v) ? String(v) : Number(v).toFixed(3)]) : []);
  $('metrics-note').textContent = m ? 'attached by the evaluator' : 'none attached (the server has no ground truth; an evaluator posts them)';
  drawSketch(ep.trajectory_m || []);
  $('trajectory').hidden = false;
  showTrajectoryPicture(id);
  loadTranscript(id);
}

function pre(text, cls) {
  const p = document.createElement('pre');
  p.className = 'pre' + (cls ? ' ' + cls : '');
  p.textContent = text;
  return p;
}

function exchangeView(x) {
  const d = document.createElement('details');
  d.className = 'exchange';
  const s = document.createElement('summary');
  s.textContent = x.purpose + (x.model ? ' · ' + x.model : '') + ' · ' + fmt(x.latency_ms, 0) + ' ms' + (x.error ? ' · ERROR: ' + x.error : '');
  if (x.error) s.className = 'msg bad';
  d.appendChild(s);
  d.appendChild(pre(x.prompt, 'prompt'));
  const imgs = document.createElement('div');
  imgs.className = 'views';
  for (const im of x.images || []) {
    if (!im.url) { imgs.appendChild(pre(im.label + ' (image dropped)', 'muted')); continue; }
    const img = document.createElement('img');
    img.className = 'view'; img.alt = im.label; img.title = im.label; img.dataset.url = im.url;
    imgs.appendChild(img);
  }
  d.appendChild(imgs);
  d.appendChild(pre(x.reply === null ? '(no reply)' : x.reply, 'reply'));
  d.addEventListener('toggle', () => {
    if (!d.open) return;
    for (const img of imgs.querySelectorAll('img[data-url]')) {
      if (!img.src) loadImage(img, img.dataset.url);
    }
  });
  return d;
}

async function loadTranscript(id) {
  const t = $('transcript');
  let r;
  try { r = await api('GET', '/api/episodes/' + id + '/transcript'); } catch (e) { return; }
  if (!r.ok || shownEpisode !== id) return;
  t.innerHTML = '';
  const tr = r.data;
  if ((tr.checklist || []).length) {
    const d = document.createElement('div');
    d.className = 'step';
    d.appendChild(pre('checklist call'));
    for (const x of tr.checklist) d.appendChild(exchangeView(x));
    t.appendChild(d);
  }
  for (const s of tr.steps || []) {
    const d = document.createElement('div');
    d.className = 'step';
    d.dataset.step = String(s.step);
    d.appendChild(pre('step ' + s.step + ' at ' + (s.position_m || []).map((v) => v.toFixed(2)).join(', ') +
      ' · ' + (s.action || '(no action)') + ' → ' + (s.outcome || '') +
      (s.waypoint_m ? ' · waypoint ' + s.waypoint_m.map((v) => v.toFixed(2)).join(', ') : '') + '\n' + (s.thought || '') +
      ((s.checklist || []).length ? '\n' + s.checklist.join('\n') : '')));
    for (const x of s.exchanges || []) d.appendChild(exchangeView(x));
    t.appendChild(d);
  }
  if (!t.children.length) t.textContent = 'no step yet';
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
