// Drive headless Chromium (Debian's /usr/bin/chromium through playwright-core) for tests/browser.
//
//   node drive.js '<json spec>'      prints one JSON line with the results
//
// spec: {url, task: "viewer" | "three" | "front", out?: screenshot PNG path, width?, height?,
//        benchmark?: frames, timeout_ms?, photos?: [paths], cameras?: path}
// WebGL2 runs in software (SwiftShader through ANGLE); the profile is a fresh temporary
// --user-data-dir (playwright's launch), removed on exit.
'use strict';
const { chromium } = require('playwright-core');
const fs = require('fs');
const os = require('os');
const path = require('path');

const FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--use-gl=angle', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
  '--disable-dev-shm-usage', '--force-color-profile=srgb'];

async function waitViewer(page, timeout) {
  await page.waitForFunction(() => document.body.dataset.ready === '1' || document.body.dataset.error,
    null, { timeout, polling: 100 });
  const error = await page.evaluate(() => document.body.dataset.error || null);
  if (error) throw new Error('viewer: ' + error);
}

async function main() {
  const spec = JSON.parse(process.argv[2]);
  const timeout = spec.timeout_ms || 120000;
  const userDir = fs.mkdtempSync(path.join(os.tmpdir(), 'treecore-chromium-'));
  const context = await chromium.launchPersistentContext(userDir, {
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium', headless: true, args: FLAGS,
    viewport: { width: spec.width || 800, height: spec.height || 600 }, deviceScaleFactor: 1,
  });
  const result = { console: [] };
  try {
    const page = context.pages()[0] || await context.newPage();
    page.on('console', (m) => result.console.push(`${m.type()}: ${m.text()}`));
    page.on('pageerror', (e) => result.console.push(`pageerror: ${e.message}`));
    page.setDefaultTimeout(timeout);
    await page.goto(spec.url, { waitUntil: 'load' });
    if (spec.task === 'viewer' && spec.expect_error) {
      await page.waitForFunction(() => document.body.dataset.error, null, { timeout, polling: 100 });
      result.error = await page.evaluate(() => document.body.dataset.error);
    } else if (spec.task === 'viewer') {
      await waitViewer(page, timeout);
      result.stats = await page.evaluate(() => window.treecoreViewer.render());
      if (spec.out) await page.locator('#view').screenshot({ path: spec.out });
      if (spec.drag) {   // orbit with the mouse, zoom with the wheel, toggle LOD with the keyboard
        const box = await page.locator('#view').boundingBox();
        const x = box.x + box.width / 2, y = box.y + box.height / 2;
        await page.mouse.move(x, y);
        await page.mouse.down();
        await page.mouse.move(x + spec.drag[0], y + spec.drag[1], { steps: 5 });
        await page.mouse.up();
        await page.mouse.wheel(0, spec.wheel || 0);
        if (spec.key) await page.keyboard.press(spec.key);
        await page.waitForTimeout(300);
        await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))));
        result.after = await page.evaluate(() => ({ orbit: window.treecoreViewer.state.orbit,
          lod: window.treecoreViewer.state.lod, guide: window.treecoreViewer.state.guide,
          share: window.treecoreViewer.stats.guide, url: location.search, frames: window.treecoreViewer.frames }));
      }
      if (spec.benchmark) {
        await page.evaluate(() => window.treecoreViewer.benchmark(3));   // warm up
        result.benchmark = await page.evaluate((n) => window.treecoreViewer.benchmark(n), spec.benchmark);
      }
      result.hud = await page.evaluate(() => document.getElementById('stats').textContent);
    } else if (spec.task === 'three') {
      await page.waitForFunction(() => window.glbResult, null, { timeout, polling: 100 });
      result.three = await page.evaluate(() => window.glbResult);
      if (spec.out) await page.locator('canvas').screenshot({ path: spec.out });
    } else if (spec.task === 'front') {
      await page.setInputFiles('#photos', spec.photos);
      if (spec.cameras) await page.setInputFiles('#cameras', spec.cameras);
      if (spec.params) await page.fill('#params', spec.params);
      await page.click('#submit');
      await page.waitForSelector('#links a#viewer-link', { timeout });
      result.stages = await page.evaluate(() => [...document.querySelectorAll('#stages li')]
        .map((li) => li.textContent.trim()));
      result.links = await page.evaluate(() => Object.fromEntries(
        [...document.querySelectorAll('#links a')].map((a) => [a.id, a.getAttribute('href')])));
      result.seen = await page.evaluate(() => window.frontSeen || []);
      if (spec.out) await page.screenshot({ path: spec.out });
      await page.click('#viewer-link');
      await waitViewer(page, timeout);
      result.viewer_url = page.url();
      result.stats = await page.evaluate(() => window.treecoreViewer.stats);
      if (spec.viewer_out) await page.locator('#view').screenshot({ path: spec.viewer_out });
    } else {
      throw new Error('unknown task ' + spec.task);
    }
  } finally {
    await context.close();
    fs.rmSync(userDir, { recursive: true, force: true });
  }
  process.stdout.write(JSON.stringify(result) + '\n');
}

main().catch((e) => { process.stderr.write(String(e && e.stack || e) + '\n'); process.exit(1); });
