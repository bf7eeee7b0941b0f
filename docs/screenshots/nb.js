// usage: node nb.js <notebook.html> <out.png>
// Screenshot of an nbconvert HTML export: the "Figure 4" section and the "Table 1" section
// (the "Also measured" cells between them are hidden), in a 1200 px wide page.
const { chromium } = require('playwright-core');
const ARGS = ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync'];
(async () => {
  const [html, out] = process.argv.slice(2);
  const browser = await chromium.launch({ executablePath: '/usr/bin/chromium', args: ARGS });
  const page = await browser.newPage({ viewport: { width: 1200, height: 1000 } });
  await page.goto('file://' + html, { waitUntil: 'load', timeout: 60000 });
  await page.waitForTimeout(2000);
  const clip = await page.evaluate(() => {
    const cells = [...document.querySelectorAll('.jp-Cell')];
    const find = (title) => cells.findIndex((c) => [...c.querySelectorAll('h2')].some((h) => h.innerText.trim() === title));
    const fig = find('Figure 4'), tab = find('Table 1'), maps = find('Maps of one run');
    for (let i = fig + 2; i < tab; i++) cells[i].style.display = 'none';
    const top = cells[fig].getBoundingClientRect().top + scrollY;
    const bottom = cells[maps].getBoundingClientRect().top + scrollY;
    return { x: 0, y: top, width: 1200, height: bottom - top };
  });
  console.log(JSON.stringify(clip));
  await page.screenshot({ path: out, clip, fullPage: true });
  await browser.close();
})();
