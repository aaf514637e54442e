// End-to-end test of the operator web console (issue 7) in headless Debian Chromium through
// playwright-core: `gta-sim run --operator-only` (drone, oracle brain) with a known operator
// token; a wrong token is refused; log in; start an episode from the instruction box; the BEV
// and the checklist update; E-STOP (confirmed on the page) stops the robot and an alert shows;
// the past-episodes page shows the episode, its trajectory picture and, once gta-sim run has
// scored it, its metrics; Ctrl-C then ends the run cleanly, and the live page marks its data
// stale once the server is gone.
// Screenshots go to $GTA_ARTIFACTS (default target/browser-artifacts/).
//
// Env: GTA_SIM (the gta-sim binary), GTA_BIN_DIR (gta-onboard and gta-offboard), optional
// GTA_ARTIFACTS, GTA_CHROMIUM (default /usr/bin/chromium), GTA_ROS_DOMAIN (default 229: every valid DDS domain id is some test's; 229 is shared with a sim range, not with another gta-tests test).
import { spawn } from 'node:child_process';
import { mkdirSync, mkdtempSync, readFileSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join, resolve } from 'node:path';
import { chromium } from 'playwright-core';

const TOKEN = 'browser-test-token-5d1e';
const here = new URL('.', import.meta.url).pathname;
const artifacts = resolve(process.env.GTA_ARTIFACTS || join(here, '..', '..', 'target', 'browser-artifacts'));
const sim = process.env.GTA_SIM;
const binDir = process.env.GTA_BIN_DIR;
if (!sim || !binDir) { console.error('set GTA_SIM and GTA_BIN_DIR'); process.exit(2); }
mkdirSync(artifacts, { recursive: true });
const work = mkdtempSync(join(tmpdir(), 'gta-browser-'));
const out = join(work, 'run');
let child = null;
let context = null;
const log = [];

function say(...a) { console.log('[browser-test]', ...a); }

function startRun() {
  const args = ['run', '--operator-only', '--vehicle', process.env.GTA_VEHICLE || 'drone', '--brain', 'oracle', '--out', out,
    '--bin-dir', binDir, '--ros-domain', process.env.GTA_ROS_DOMAIN || '229', '--max-steps', '40',
    // a quarter of the default camera's pixels: whole frames arrive on a loaded machine
    '--camera', '160x120@15'];
  say('starting', sim, args.join(' '));
  child = spawn(sim, args, { env: { ...process.env, GTA_OPERATOR_TOKEN: TOKEN }, detached: true, stdio: ['ignore', 'pipe', 'pipe'] });
  const exited = new Promise((res) => child.on('exit', (code, signal) => res({ code, signal })));
  const url = new Promise((res, rej) => {
    let buf = '';
    const onData = (d) => {
      buf += d;
      let i;
      while ((i = buf.indexOf('\n')) >= 0) {
        const line = buf.slice(0, i); buf = buf.slice(i + 1);
        log.push(line);
        console.log('[gta-sim]', line);
        const m = line.match(/operator console: (http:\/\/\S+\/) .*oracle block in (\S+?)\)/);
        if (m) res({ url: m[1], oracle: m[2] });
      }
    };
    child.stdout.on('data', onData);
    child.stderr.on('data', onData);
    exited.then((e) => rej(new Error('gta-sim exited before the console was up: ' + JSON.stringify(e))));
    // unref: a pending limit must not keep node alive once the test is done
    setTimeout(() => rej(new Error('gta-sim printed no operator console URL in 300 s')), 300_000).unref();
  });
  return { url, exited };
}

async function shot(page, name) {
  await page.screenshot({ path: join(artifacts, name + '.png'), fullPage: true });
  say('screenshot', name);
}

async function main() {
  const run = startRun();
  const { url, oracle } = await run.url;
  say('console at', url);

  context = await chromium.launchPersistentContext(join(work, 'profile'), {
    executablePath: process.env.GTA_CHROMIUM || '/usr/bin/chromium',
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    viewport: { width: 1400, height: 1000 },
  });
  const page = context.pages()[0] || await context.newPage();
  page.on('console', (m) => { if (m.type() === 'error') say('page console error:', m.text()); });
  await page.goto(url);

  // A wrong token is refused.
  await page.fill('#token', 'not-the-token');
  await page.click('#login-btn');
  await page.waitForFunction(() => /Refused/.test(document.getElementById('login-msg').textContent), null, { timeout: 10_000 });
  if (!(await page.isHidden('#app'))) throw new Error('the console opened with a wrong token');
  await shot(page, '01-wrong-token');

  // The right one: the live view, fed by the stream.
  await page.fill('#token', TOKEN);
  await page.click('#login-btn');
  await page.waitForSelector('#app', { state: 'visible', timeout: 10_000 });
  await page.waitForFunction(() => document.getElementById('conn').textContent === 'live', null, { timeout: 20_000 });
  await page.waitForFunction(() => document.getElementById('st-link').textContent.startsWith('connected'), null, { timeout: 20_000 });
  await shot(page, '02-logged-in');

  // Start an episode from the instruction box (the oracle block from gta-sim's file).
  await page.fill('#instruction', 'Fly to the goal of this benchmark episode and stop there.');
  await page.click('#controls summary');
  await page.fill('#oracle', readFileSync(oracle, 'utf8'));
  await page.click('#start');
  await page.waitForFunction(() => /^Start: OK/.test(document.getElementById('ack').textContent), null, { timeout: 20_000 });
  say('ack:', await page.textContent('#ack'));

  // The BEV and the checklist update as steps come in.
  await page.waitForFunction(() => document.getElementById('bev').dataset.step !== undefined, null, { timeout: 180_000 });
  await page.waitForFunction(() => document.querySelectorAll('#checklist li').length > 0, null, { timeout: 180_000 });
  const firstBev = await page.getAttribute('#bev', 'data-step');
  await page.waitForFunction((s) => document.getElementById('bev').dataset.step !== s, firstBev, { timeout: 180_000 });
  say('BEV at step', await page.getAttribute('#bev', 'data-step'), '; checklist:', await page.$$eval('#checklist li', (l) => l.map((x) => x.textContent)));
  await shot(page, '03-running');

  // E-STOP, confirmed on the page.
  await page.click('#estop');
  await page.waitForSelector('#confirm', { state: 'visible' });
  await shot(page, '04-estop-confirm');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => /^E-STOP: (ACCEPTED|REFUSED)/.test(document.getElementById('ack').textContent), null, { timeout: 20_000 });
  const ack = await page.textContent('#ack');
  say('E-STOP ack:', ack);
  if (!ack.startsWith('E-STOP: ACCEPTED')) throw new Error('the robot did not accept the E-STOP: ' + ack);
  // The robot stops: the episode ends, and the robot says so in an alert.
  await page.waitForFunction(() => !['running', 'starting', 'paused'].includes(document.getElementById('st-episode').dataset.status), null, { timeout: 30_000 });
  await page.waitForFunction(() => [...document.querySelectorAll('#alerts li')].some((l) => /stop/i.test(l.textContent)), null, { timeout: 30_000 });
  say('episode:', await page.textContent('#st-episode'), '; alerts:', await page.$$eval('#alerts li', (l) => l.map((x) => x.textContent)));
  await shot(page, '05-estopped');

  // The past-episodes page shows it.
  await page.click('#nav-episodes');
  await page.waitForFunction(() => document.querySelectorAll('#episode-list tbody tr').length > 0, null, { timeout: 10_000 });
  // with the server's trajectory picture of it
  await page.waitForFunction(() => {
    const img = document.getElementById('trajectory-picture');
    return !img.hidden && img.complete && img.naturalWidth > 0;
  }, null, { timeout: 10_000 });
  await shot(page, '06-episodes');

  // The episode ended: gta-sim run scores it on the simulator's truth, attaches the scores to
  // the server's record and keeps the console up; the page shows them once reloaded.
  const scoredBy = Date.now() + 120_000;
  while (!log.some((l) => l.startsWith('episode scored:'))) {
    if (Date.now() > scoredBy) throw new Error('gta-sim run did not score the episode within 120 s');
    if (child.exitCode !== null || child.signalCode !== null) throw new Error('gta-sim run exited before scoring the episode');
    await new Promise((r) => setTimeout(r, 250));
  }
  await page.click('#nav-live');
  await page.click('#nav-episodes');
  await page.waitForFunction(() => document.getElementById('metrics-note').textContent === 'attached by the evaluator', null, { timeout: 20_000 });
  const metrics = await page.$$eval('#episode-metrics dd', (dds) => Object.fromEntries(dds.map((d) => [d.dataset.key, d.textContent])));
  say('metrics on the page:', JSON.stringify(metrics));
  for (const k of ['success', 'spl', 'distance_to_goal', 'ndtw']) {
    if (!(k in metrics) || !Number.isFinite(Number(metrics[k]))) throw new Error('the page shows no number for ' + k + ': ' + JSON.stringify(metrics));
  }
  const listed = await page.textContent('#episode-list tbody tr td:last-child');
  if (!/success/.test(listed)) throw new Error('the episode list shows no metrics: ' + listed);
  await shot(page, '07-episode-metrics');

  // Ctrl-C ends the run cleanly.
  process.kill(child.pid, 'SIGINT');
  const exit = await Promise.race([run.exited, new Promise((r) => setTimeout(() => r(null), 60_000).unref())]);
  say('gta-sim exit:', JSON.stringify(exit));
  if (!exit) throw new Error('gta-sim run did not end after Ctrl-C');
  if (exit.code !== 0) throw new Error('gta-sim run ended with ' + JSON.stringify(exit) + ' after the episode and Ctrl-C');

  // The server is gone: the live page says its data is stale (and keeps trying to reconnect).
  await page.click('#nav-live');
  await page.waitForFunction(() => /^STALE: no update for/.test(document.getElementById('conn').textContent), null, { timeout: 30_000 });
  say('after the server went:', await page.textContent('#conn'));
  await shot(page, '08-stale');
}

async function cleanup() {
  if (context) await context.close().catch(() => {});
  if (child && child.exitCode === null && child.signalCode === null) {
    try { process.kill(-child.pid, 'SIGINT'); } catch (e) { /* gone */ }
    await new Promise((r) => setTimeout(r, 5000));
    try { process.kill(-child.pid, 'SIGKILL'); } catch (e) { /* gone */ }
  }
  rmSync(work, { recursive: true, force: true });
}

try {
  await main();
  await cleanup();
  say('PASS; screenshots in', artifacts);
  process.exit(0);
} catch (e) {
  say('FAIL:', e && e.stack ? e.stack : e);
  for (const p of (context ? context.pages() : [])) await shot(p, 'failure').catch(() => {});
  await cleanup();
  process.exit(1);
}
