#!/usr/bin/env node
// Drives the bridge's operator console in headless Chromium, step by step, for
// tests/tests/bridge_console.rs (which checks the daemon's state by its own means between steps).
//
//   node console-test.js --url http://127.0.0.1:PORT/ --token TOKEN --out DIR [--chromium PATH]
//
// After each step it prints one line `STEP <name> <json>` and waits for `next` on stdin (any
// other line, or the end of stdin, stops it). Steps: `live` (the page loaded and its cycle
// counter changed), `enabled` (token entered, Enable pressed, the page shows Enabled), `session`
// (session `short.toml` chosen and started, the page shows it running, 4 s of motion), `estop`
// (E-STOP pressed while it runs, the page shows EStop), `refused` (Enable pressed again: the
// page shows the daemon's refusal). Screenshots go to DIR (`SHOT <path>` lines). A failure
// prints `FAIL <message>` and exits 1; a console error or an uncaught exception of the page is a
// failure.
'use strict';

const fs = require('fs');
const os = require('os');
const path = require('path');
const readline = require('readline');
const { chromium } = require('playwright-core');

const args = {};
for (let i = 2; i < process.argv.length; i += 2) args[process.argv[i].replace(/^--/, '')] = process.argv[i + 1];
const executablePath = args.chromium || '/usr/bin/chromium';
for (const k of ['url', 'token', 'out']) {
  if (!args[k]) { console.log(`FAIL missing --${k}`); process.exit(2); }
}

const lines = [];
let waiting = null;
const rl = readline.createInterface({ input: process.stdin });
rl.on('line', (l) => { if (waiting) { const w = waiting; waiting = null; w(l); } else lines.push(l); });
rl.on('close', () => { if (waiting) { const w = waiting; waiting = null; w(null); } else lines.push(null); });
const nextLine = () => (lines.length ? Promise.resolve(lines.shift()) : new Promise((r) => { waiting = r; }));

async function step(name, data) {
  console.log(`STEP ${name} ${JSON.stringify(data)}`);
  const answer = await nextLine();
  if (answer !== 'next') throw new Error(`stopped by the test after step ${name} (${answer})`);
}

async function main() {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'hiprehab-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {
    executablePath,
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    viewport: { width: 1400, height: 1000 },
  });
  const problems = [];
  const page = context.pages()[0] || await context.newPage();
  // Chromium logs every 4xx answer of fetch() as a console error; the page shows those (a refusal)
  // itself, so only other errors count
  const expected = /^Failed to load resource: the server responded with a status of (401|403|409)/;
  page.on('console', (m) => {
    if (m.type() === 'error' && !expected.test(m.text())) problems.push('console error: ' + m.text());
  });
  page.on('pageerror', (e) => problems.push('page error: ' + e.message));
  const check = () => { if (problems.length) throw new Error(problems.join('; ')); };
  const shot = async (name) => {
    const p = path.join(args.out, name);
    await page.screenshot({ path: p });
    console.log(`SHOT ${p}`);
  };
  try {
    await page.goto(args.url, { waitUntil: 'load' });
    // live values change: the cycle counter, and a motor card drawn from the frames
    await page.waitForFunction(() => /^\d+$/.test(document.getElementById('cycle').textContent), null, { timeout: 10000 });
    const first = Number(await page.textContent('#cycle'));
    await page.waitForFunction((c) => Number(document.getElementById('cycle').textContent) > c, first, { timeout: 10000 });
    const second = Number(await page.textContent('#cycle'));
    await page.waitForSelector('#motor-cards .card', { timeout: 5000 });
    check();
    await step('live', { first, second, state: await page.textContent('#state') });

    await page.fill('#token', args.token);
    await page.click('#btn-token');
    await page.waitForFunction(() => document.getElementById('auth').textContent === 'operator', null, { timeout: 5000 });
    await page.click('#btn-enable');
    await page.waitForFunction(() => document.getElementById('state').textContent === 'enabled', null, { timeout: 5000 });
    const answer = await page.textContent('#answer');
    if (!answer.startsWith('enable: accepted')) throw new Error(`the page shows ${JSON.stringify(answer)} after Enable`);
    // a second of live plots while enabled
    await page.waitForTimeout(1000);
    check();
    await shot('console-enabled.png');
    await step('enabled', { answer });

    // a session from the page: the plots move
    await page.selectOption('#session-select', args.session || 'short.toml');
    await page.click('#btn-start');
    await page.waitForFunction(() => /running/.test(document.getElementById('session-status').textContent), null, { timeout: 5000 });
    await page.waitForTimeout(4000);
    check();
    await shot('console-session.png');
    await step('session', { status: await page.textContent('#session-status') });

    check();
    await page.click('#btn-estop');
    await page.waitForFunction(() => document.getElementById('state').textContent === 'estop', null, { timeout: 5000 });
    const estop = await page.textContent('#answer');
    if (!estop.startsWith('E-STOP: accepted')) throw new Error(`the page shows ${JSON.stringify(estop)} after E-STOP`);
    await page.waitForTimeout(300);
    check();
    await step('estop', { answer: estop });

    // the daemon's refusal, shown as it gave it: no Enable out of EStop
    await page.click('#btn-enable');
    await page.waitForFunction(() => document.getElementById('answer').textContent.startsWith('enable: REFUSED'), null, { timeout: 5000 });
    const refused = await page.textContent('#answer');
    check();
    await shot('console-estop.png');
    await step('refused', { answer: refused });
  } catch (e) {
    try { await shot('console-failure.png'); } catch (_) { /* the failure is reported below */ }
    throw e;
  } finally {
    await context.close();
    fs.rmSync(profile, { recursive: true, force: true });
  }
}

main().then(() => process.exit(0), (e) => { console.log(`FAIL ${String(e && e.message || e).split('\n')[0]}`); process.exit(1); });
