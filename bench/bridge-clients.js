#!/usr/bin/env node
// The clients of bench/bridge-cost.sh: for --seconds, headless Chromium keeps the bridge's
// operator console open (--console URL) and, in a second tab, a Foxglove WebSocket client (foxglove.sdk.v1, the SDK's name of foxglove.websocket.v1)
// (--foxglove ws://HOST:PORT) subscribed to every advertised channel. Prints one JSON line: the
// console's live updates seen and the Foxglove messages received, so the run shows both clients
// were really attached. Uses the playwright-core of tests/browser (npm ci there first).
'use strict';
const path = require('path');
const fs = require('fs');
const os = require('os');
const { chromium } = require(path.join(__dirname, '..', 'tests', 'browser', 'node_modules', 'playwright-core'));

const args = {};
for (let i = 2; i < process.argv.length; i += 2) args[process.argv[i].replace(/^--/, '')] = process.argv[i + 1];
const seconds = Number(args.seconds || 30);

async function main() {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'hiprehab-bench-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: args.chromium || '/usr/bin/chromium',
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync',
      // the Foxglove client runs in a blank page, which Chromium's local-network-access rule
      // would forbid to reach 127.0.0.1 (the Foxglove app, a desktop program, has no such rule)
      '--disable-features=LocalNetworkAccessChecks'],
  });
  try {
    const consolePage = context.pages()[0] || await context.newPage();
    await consolePage.goto(args.console, { waitUntil: 'load' });
    const fox = await context.newPage();
    // a blank page: the console's own page forbids connections to other origins (its
    // Content-Security-Policy), as it should
    await fox.goto('about:blank');
    await fox.evaluate((url) => {
      window.foxCount = 0; window.foxChannels = 0; window.foxError = null;
      const ws = new WebSocket(url, ['foxglove.sdk.v1', 'foxglove.websocket.v1']);
      ws.binaryType = 'arraybuffer';
      ws.onerror = () => { window.foxError = 'websocket error'; };
      ws.onmessage = (ev) => {
        if (typeof ev.data === 'string') {
          const m = JSON.parse(ev.data);
          if (m.op === 'advertise') {
            window.foxChannels += m.channels.length;
            ws.send(JSON.stringify({ op: 'subscribe', subscriptions: m.channels.map((c, i) => ({ id: i + 1, channelId: c.id })) }));
          }
        } else if (new Uint8Array(ev.data)[0] === 1) {
          window.foxCount += 1;
        }
      };
    }, args.foxglove);
    const t0 = Date.now();
    await new Promise((r) => setTimeout(r, seconds * 1000));
    const fox_state = await fox.evaluate(() => ({ messages: window.foxCount, channels: window.foxChannels, error: window.foxError }));
    const shot = args.out ? path.join(args.out, 'bridge-cost-console.png') : null;
    if (shot) await consolePage.screenshot({ path: shot, fullPage: true });
    console.log(JSON.stringify({ seconds: (Date.now() - t0) / 1000, foxglove: fox_state, screenshot: shot }));
  } finally {
    await context.close();
  }
}
main().catch((e) => { console.log(JSON.stringify({ error: String(e) })); process.exit(1); });
