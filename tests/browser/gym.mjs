// A participant teaches a Gymnasium task in Debian's chromium: the consent page, the
// instructions, the teaching page with the task's own frame (FrozenLake's text, or with
// `picture` a task's own picture, MiniGrid's), a reward with the Good button and one with Bad at
// later steps, "Test Sophie" and the end screen. Screenshots to OUTDIR.
// Usage: node gym.mjs BASE_URL OUTDIR desktop|phone PARTICIPANT_ID [picture]
// Prints one JSON line of what it saw.
import { launch, openScreen } from './launch.mjs';

const [base, outdir, device, participant, kind] = process.argv.slice(2);
const phone = device === 'phone';
const picture = kind === 'picture';
const name = picture ? 'grid' : 'gym';
const browser = await launch();
const context = await openScreen(browser, device);
const page = await context.newPage();
const shot = what => page.screenshot({ path: `${outdir}/${device}-${name}-${what}.png` });
const seen = { device };
const step = () => page.evaluate(() => state && state.started ? state.step : -1);
// The frame as drawn: its text is the map, and the agent's cell is the one marked.
const frame = () => page.innerHTML('#frame');
// Waits until the step on screen is past `after`.
async function past(after) {
  await page.waitForFunction(s => state && state.started && state.step > s, after, { timeout: 20000 });
}
// The page's own click: a tap on a phone.
const press = sel => phone ? page.tap(sel) : page.click(sel);

try {
  await page.goto(`${base}/?PROLIFIC_PID=${participant}`);
  await page.check('#agree');
  await page.click('#start');
  await page.waitForURL(/\/instructions\?token=/);
  await page.click('#begin');
  await page.waitForURL(/\/teach\?token=/);
  if (picture) {
    // The task's own picture, decoded by the browser.
    await page.waitForFunction(() => {
      const img = document.querySelector('#frame img.picture');
      return img && img.complete && img.naturalWidth > 0;
    }, null, { timeout: 20000 });
    seen.picture_width = await page.evaluate(() => document.querySelector('#frame img.picture').naturalWidth);
  } else {
    await page.waitForFunction(() => document.getElementById('frame').textContent.includes('G'), null, { timeout: 20000 });
    seen.marked = await page.locator('#frame mark').count();
  }
  seen.kitchen_hidden = await page.locator('#kitchen').isHidden();
  seen.first_frame = await frame();
  // The frame follows the agent: wait until it shows another state than the first.
  await page.waitForFunction(f => document.getElementById('frame').innerHTML !== f, seen.first_frame, { timeout: 20000 });
  seen.frame_changed = true;
  await shot('1-teaching');
  // Everything needed while teaching is on screen without scrolling.
  const fits = async sel => {
    const b = await page.locator(sel).boundingBox();
    return b !== null && b.y >= 0 && b.y + b.height <= (phone ? 667 : 760);
  };
  seen.frame_on_screen = await fits('#frame');
  seen.good_on_screen = await fits('#good');
  // A key that points at an object in the kitchen points at nothing here: nothing is said or sent.
  await page.keyboard.press('1');
  await page.waitForTimeout(300);
  seen.pointed_text = await page.textContent('#pointed');
  const s0 = await step();
  await press('#good');
  seen.good_step = s0;
  await past(s0 + 1);
  const s1 = await step();
  await press('#bad');
  seen.bad_step = s1;
  await page.waitForFunction(() => Number(document.getElementById('sent').textContent) >= 2, null, { timeout: 10000 });
  seen.sent = Number(await page.textContent('#sent'));
  await press('#test');
  await page.waitForSelector('#end:not([hidden])', { timeout: 30000 });
  seen.score = await page.textContent('#score');
  await shot('2-end');
} catch (e) {
  seen.error = String(e);
  try { await shot('error'); } catch {}
}
console.log(JSON.stringify(seen));
await browser.close();
