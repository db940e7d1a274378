// Drive report/viewer.html in headless Chromium (playwright-core): used by tests/report/test_viewer.py.
// usage: node viewer_check.js URL OUT_DIR   (NODE_PATH must hold playwright-core)
const { chromium } = require('playwright-core');
const [url, out] = process.argv.slice(2);
(async () => {
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync',
      '--use-gl=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
  });
  const page = await browser.newPage({ viewport: { width: 800, height: 400 } });
  const errors = [], failed = [];
  page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
  page.on('pageerror', (e) => errors.push(String(e)));
  page.on('requestfailed', (r) => failed.push(r.url()));
  page.on('response', (r) => { if (r.status() >= 400) failed.push(`${r.status()} ${r.url()}`); });
  await page.goto(url);
  await page.waitForFunction(() => window.viewerReady === true || document.getElementById('msg')?.textContent.startsWith('error'), null, { timeout: 60000 });
  const frames = await page.evaluate(() => window.viewer ? window.viewer.state.clip.frames : 0);
  const shots = [];
  if (frames) {
    for (const k of [0, Math.floor(frames / 2)]) {
      await page.evaluate((k) => window.viewer.setFrame(k), k);
      const f = `${out}/frame_${k}.png`;
      await page.locator('canvas').screenshot({ path: f });
      shots.push(f);
    }
    await page.click('#play');  // play: the frame counter must advance on its own
    const before = await page.evaluate(() => window.viewer.state.frame);
    await page.waitForTimeout(800);
    const after = await page.evaluate(() => window.viewer.state.frame);
    await page.click('#play');
    console.log(JSON.stringify({ frames, errors, failed, shots, played: [before, after] }));
  } else {
    console.log(JSON.stringify({ frames, errors, failed, shots, played: null }));
  }
  await browser.close();
})().catch((e) => { console.log(JSON.stringify({ fatal: String(e) })); process.exit(1); });
