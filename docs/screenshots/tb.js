// usage: node tb.js <tensorboard base url> <out dir>
// Writes tensorboard_custom_scalars.png and tensorboard_hparams.png.
const { chromium } = require('playwright-core');
const ARGS = ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync'];
(async () => {
  const [base, out] = process.argv.slice(2);
  const browser = await chromium.launch({ executablePath: '/usr/bin/chromium', args: ARGS });

  // Custom Scalars: both categories are expanded by default; wait until every chart has drawn.
  let page = await browser.newPage({ viewport: { width: 1600, height: 1180 } });
  await page.goto(base + '/#custom_scalars');
  await page.locator('tf-custom-scalar-margin-chart-card, tf-custom-scalar-multi-line-chart-card').first().waitFor();
  await page.waitForTimeout(8000);
  await page.screenshot({ path: out + '/tensorboard_custom_scalars.png' });
  await page.close();

  // HParams, table view: show the settings that differ between runs (agent, seed) next to the
  // final metrics; hide the constant defaults that are ticked at first; narrow the columns so
  // all five metrics fit.
  page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  await page.goto(base + '/#hparams');
  const box = (name) => page.locator('paper-checkbox', { hasText: new RegExp('^\\s*' + name.replace(/\./g, '\\.') + '\\s*$') }).first();
  await box('agent').waitFor();
  await page.waitForTimeout(3000);
  const want = { 'agent': true, 'seed': true,
    'count.beta': false, 'env.id': false, 'env.map_file': false, 'env.slip': false };
  for (const [name, on] of Object.entries(want)) {
    const b = box(name);
    if (((await b.getAttribute('aria-checked')) === 'true') !== on) { await b.click(); await page.waitForTimeout(500); }
  }
  await page.waitForTimeout(2000);
  await page.locator('vaadin-grid-column').evaluateAll((cols) => {
    cols.forEach((c, i) => { c.width = i === 0 ? '12em' : i === 2 ? '8em' : i === 3 ? '5em' : i > 3 ? '9.5em' : c.width; });
  });
  await page.waitForTimeout(2000);
  await page.screenshot({ path: out + '/tensorboard_hparams.png' });
  await browser.close();
})();
