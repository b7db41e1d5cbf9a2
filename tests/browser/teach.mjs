// Teaches Sophie through the page, as a person would: consent, drag a positive then a negative
// reward, click an object, press "Test Sophie", wait for the score, take a screenshot.
// Usage: node teach.mjs BASE_URL SCREENSHOT.png   (prints one JSON line of what it saw)
import { chromium } from 'playwright-core';

const [base, shot] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
         '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1050, height: 720 } });
const seen = {};
try {
  await page.goto(base + '/');
  await page.check('#agree');
  await page.click('#start');
  await page.waitForURL(/\/teach\?token=/);
  seen.token = new URL(page.url()).searchParams.get('token');
  await page.waitForSelector('#object-flour', { timeout: 20000 });
  await page.waitForSelector('#status.ok');
  const box = await page.locator('#kitchen').boundingBox();
  const x = box.x + box.width / 2, y = box.y + box.height / 2 + 150;
  // A positive reward: press on the floor of the kitchen and drag up.
  await page.mouse.move(x, y);
  await page.mouse.down();
  await page.mouse.move(x, y - 60, { steps: 5 });
  await page.mouse.move(x, y - 110, { steps: 5 });
  seen.bar_while_dragging = await page.locator('#bar').getAttribute('fill');
  await page.mouse.up();
  await page.waitForTimeout(700);
  // A negative reward: drag down.
  await page.mouse.move(x, y - 150);
  await page.mouse.down();
  await page.mouse.move(x, y - 100, { steps: 5 });
  await page.mouse.move(x, y - 60, { steps: 5 });
  seen.bar_negative = await page.locator('#bar').getAttribute('fill');
  await page.mouse.up();
  await page.waitForTimeout(700);
  // Guidance: click the flour.
  await page.click('#object-flour');
  await page.waitForTimeout(700);
  // A drag screenshot for the record: the kitchen, Sophie and the reward bar.
  await page.mouse.move(x, y);
  await page.mouse.down();
  await page.mouse.move(x, y - 90, { steps: 5 });
  await page.screenshot({ path: shot });
  await page.mouse.up();
  await page.waitForTimeout(400);
  seen.sent = Number(await page.textContent('#sent'));
  await page.click('#test');
  await page.waitForFunction(() => document.getElementById('score').textContent.length > 0, null, { timeout: 60000 });
  seen.score = await page.textContent('#score');
  seen.status = await page.textContent('#status');
} finally {
  console.log(JSON.stringify(seen));
  await browser.close();
}
