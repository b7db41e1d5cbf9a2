// A remote teacher's page (`tutelage teach`) in chromium: waits for the kitchen, then sends
// rewards with the keyboard on the reward bar, as a person would: +0.4, -0.3, +0.2; then waits
// for the end of the run and checks the end screen's controls.
// Usage: node remote.mjs PAGE_URL    (prints one JSON line of what it saw)
import { launch, openScreen } from './launch.mjs';
import { dead } from './controls.mjs';

const [url] = process.argv.slice(2);
const browser = await launch();
const page = await (await openScreen(browser, 'desktop')).newPage();
const seen = {};
try {
  await page.goto(url);
  await page.waitForSelector('#object-flour', { timeout: 30000 });
  await page.waitForSelector('#status.ok');
  for (const [key, n] of [['ArrowUp', 4], ['ArrowDown', 3], ['ArrowUp', 2]]) {
    await page.focus('#reward');
    for (let i = 0; i < n; i++) await page.keyboard.press(key);
    await page.keyboard.press('Enter');
    await page.waitForTimeout(600);
  }
  await page.waitForFunction(() => Number(document.getElementById('sent').textContent) >= 3, null, { timeout: 10000 });
  seen.sent = Number(await page.textContent('#sent'));
  seen.status = await page.textContent('#status');
  // The session's end screen, as the remote teacher sees it when the run is over: nothing on it
  // that does nothing (its "Continue" once showed, leading nowhere).
  await page.waitForSelector('#end:not([hidden])', { timeout: 90000 });
  seen.end_dead = await dead(page);
} finally {
  console.log(JSON.stringify(seen));
  await browser.close();
}
