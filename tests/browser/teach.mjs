// A participant's whole flow in Debian's chromium, as a person would go through it: the consent
// page (first refusing, then agreeing), the instructions, the teaching page (a reward dragged on
// the reward bar while Sophie acts on, a negative one, a tap on an object, a swipe on the kitchen
// that must not send anything), "Test Sophie", the end screen, the questionnaire and the
// completion code. Screenshots of each page are written to OUTDIR.
// Usage: node teach.mjs BASE_URL OUTDIR desktop|phone PARTICIPANT_ID
// Prints one JSON line of what it saw.
import { launch, openScreen } from './launch.mjs';
import { dead } from './controls.mjs';

const [base, outdir, device, participant] = process.argv.slice(2);
const phone = device === 'phone';
const browser = await launch();
const context = await openScreen(browser, device);
const page = await context.newPage();
// The whole page; or, during a drag, what is on screen: a full-page shot lays the page out again at
// its full height, which moves the bar under a held finger (a reward held on a phone then read
// as -1).
// Each page of the flow is also checked for controls that do nothing (`controls.mjs`).
const seen = { device, dead: {} };
const shot = async (name, fullPage = true) => {
  await page.screenshot({ path: `${outdir}/${device}-${name}.png`, fullPage });
  if (fullPage) seen.dead[name] = await dead(page);
};
const cdp = phone ? await context.newCDPSession(page) : null;

// A drag from (x, y) by dy pixels, held for `holdMs` before the release: a finger on a phone,
// the mouse on a desktop.
async function drag(x, y, dy, holdMs, during) {
  if (phone) {
    const pt = yy => [{ x, y: yy, id: 1 }];
    await cdp.send('Input.dispatchTouchEvent', { type: 'touchStart', touchPoints: pt(y) });
    for (let i = 1; i <= 8; i++) {
      await cdp.send('Input.dispatchTouchEvent', { type: 'touchMove', touchPoints: pt(y + dy * i / 8) });
    }
    if (during) await during();
    await page.waitForTimeout(holdMs);
    await cdp.send('Input.dispatchTouchEvent', { type: 'touchEnd', touchPoints: [] });
  } else {
    await page.mouse.move(x, y);
    await page.mouse.down();
    await page.mouse.move(x, y + dy / 2, { steps: 5 });
    await page.mouse.move(x, y + dy, { steps: 5 });
    if (during) await during();
    await page.waitForTimeout(holdMs);
    await page.mouse.up();
  }
}

const sent = async () => Number(await page.textContent('#sent'));
const step = () => page.evaluate(() => state && state.started ? state.step : -1);

try {
  await page.goto(`${base}/?PROLIFIC_PID=${participant}`);
  seen.viewport_tag = await page.locator('meta[name=viewport]').count();
  seen.consent_text = (await page.textContent('#consent-text')).slice(0, 200);
  await shot('1-consent');
  // Start without ticking the box: the browser itself holds the form back (it is required).
  await page.click('#start');
  seen.held_back = page.url().endsWith(`/?PROLIFIC_PID=${participant}`);
  await page.check('#agree');
  await page.click('#start');
  await page.waitForURL(/\/instructions\?token=/);
  seen.token = new URL(page.url()).searchParams.get('token');
  await shot('2-instructions');
  await page.click('#begin');
  await page.waitForURL(/\/teach\?token=/);
  await page.waitForSelector('#object-flour', { timeout: 20000 });
  await page.waitForSelector('#status.ok');
  // The page fits the screen: nothing wider than the viewport.
  seen.scroll_width = await page.evaluate(() => document.documentElement.scrollWidth);
  // Where the buttons end on the page, before anything scrolls: on a phone, within its first
  // screen (667 px high).
  // The objects' names as they read on the screen (the font size times the drawing's scale),
  // and whether any is drawn over a shelf's plank.
  seen.smallest_label = await page.evaluate(() => Math.min(...[...document.querySelectorAll('#kitchen .object > text')]
    .map(t => parseFloat(getComputedStyle(t).fontSize) * t.getScreenCTM().a)));
  // The ring the stations make: drawn, readable, inside the drawing and over nothing else.
  seen.ring = await page.evaluate(() => {
    const t = document.querySelector('#ring > text');
    if (!t) return null;
    const box = e => e.getBoundingClientRect(), m = t.getScreenCTM(), r = box(t);
    const others = [...document.querySelectorAll('#kitchen .object, #sophie, #kitchen > g:not(#ring) > text')].map(box);
    const k = box(document.getElementById('kitchen'));
    return { text: t.textContent, px: parseFloat(getComputedStyle(t).fontSize) * Math.hypot(m.a, m.b),
      overlaps: others.filter(o => r.left < o.right && o.left < r.right && r.top < o.bottom && o.top < r.bottom).length,
      inside: r.left >= k.left - 1 && r.right <= k.right + 1 && r.top >= k.top - 1 && r.bottom <= k.bottom + 1 };
  });
  seen.labels_over_planks = await page.evaluate(() => {
    const box = e => e.getBoundingClientRect();
    const planks = [...document.querySelectorAll('#kitchen rect[fill="#8a6a40"]')].map(box);
    return [...document.querySelectorAll('#kitchen .object > text')].map(t => [t.textContent, box(t)])
      .filter(([, l]) => planks.some(p => l.left < p.right && p.left < l.right && l.top < p.bottom && p.top < l.bottom))
      .map(([name]) => name);
  });
  // An episode that ends in a disaster is said over the drawing, on the first screen: the page is
  // handed the state the gateway would send after one (a disaster cannot be counted on in a few
  // seconds of teaching).
  seen.disaster_said = await page.evaluate(() => {
    const s = JSON.parse(JSON.stringify(state));
    s.episodes = [...(state.episodes || []), { episode: 1000, outcome: 'disaster' }];
    s.last_action = 'USE flour on tray';
    render(s);
    const ev = document.getElementById('event'), b = ev.getBoundingClientRect();
    return { text: ev.textContent, shown: !ev.hidden, top: b.top + window.scrollY, bottom: b.bottom + window.scrollY };
  });
  seen.buttons_bottom = await page.evaluate(() => Math.max(...['good', 'bad', 'test'].map(id =>
    document.getElementById(id).getBoundingClientRect().bottom + window.scrollY)));
  seen.kitchen_width = (await page.locator('#kitchen').boundingBox()).width;
  seen.dead['3-teaching'] = await dead(page);
  // The reward bar where it is once the page has settled (Sophie's first actions re-render it):
  // on screen, its box read just before the drag.
  await page.waitForTimeout(300);
  await page.locator('#reward').scrollIntoViewIfNeeded();
  const bar = await page.locator('#reward').boundingBox();
  const x = bar.x + bar.width / 2, y = bar.y + bar.height / 2;
  seen.bar_box = bar;

  // A positive reward held for 1.6 s: Sophie acts during the drag; the reward must go to the
  // action on screen when the finger went down.
  let pressed = null;
  await drag(x, y, -bar.height * 0.35, 1600, async () => {
    pressed = await page.evaluate(() => press && press.step);
    seen.credit_while_dragging = await page.textContent('#credit-to');
    seen.bar_positive = await page.locator('#bar').getAttribute('fill');
    seen.sign_positive = await page.textContent('#bar-sign');
    await shot('3-teaching-drag', false);
  });
  seen.pressed_step = pressed;
  seen.step_at_release = await step();
  await page.waitForTimeout(500);
  // A negative reward.
  await drag(x, y, bar.height * 0.3, 100, async () => {
    seen.bar_negative = await page.locator('#bar').getAttribute('fill');
    seen.sign_negative = await page.textContent('#bar-sign');
  });
  await page.waitForTimeout(500);
  // Guidance: tap the flour.
  await page.locator('#object-flour').click();
  seen.pointed_now = await page.textContent('#pointed');
  await page.waitForFunction(() => !document.getElementById('pointed').textContent.startsWith('You pointed'), null, { timeout: 10000 });
  seen.pointed_after = await page.textContent('#pointed');
  await page.waitForTimeout(200);
  seen.sent_before_swipe = await sent();
  // A swipe on the kitchen is not a reward.
  const k = await page.locator('#kitchen').boundingBox();
  await drag(k.x + k.width / 2, k.y + k.height * 0.6, -80, 100);
  await page.waitForTimeout(700);
  seen.sent_after_swipe = await sent();
  // The keyboard: focus the reward bar, arrow up three times, Enter.
  await page.focus('#reward');
  for (let i = 0; i < 3; i++) await page.keyboard.press('ArrowUp');
  await page.keyboard.press('Enter');
  await page.waitForTimeout(500);
  seen.sent = await sent();
  await page.click('#test');
  await page.waitForSelector('#end:not([hidden])', { timeout: 60000 });
  seen.score = await page.textContent('#score');
  seen.phase_at_end = await page.textContent('#phase');
  await shot('4-end-of-session');
  await page.click('#continue');
  await page.waitForURL(/\/questions\?token=/);
  // Send with one question unanswered: the page says which.
  await page.check('input[name=q_understood][value="6"]');
  await page.evaluate(() => { for (const i of document.querySelectorAll('[required]')) i.removeAttribute('required'); });
  await page.click('#submit-answers');
  seen.missing = await page.textContent('.error');
  await page.check('input[name=q_understood][value="6"]');
  await page.check('input[name=q_negative_meant][value="undo it"]');
  await page.fill('textarea[name=q_strategy]', 'I rewarded what moved towards the cake.');
  await shot('5-questions');
  await page.click('#submit-answers');
  await page.waitForURL(/\/end\?token=/);
  seen.completion_code = await page.textContent('#completion-code');
  await shot('6-completion');
} finally {
  console.log(JSON.stringify(seen));
  await browser.close();
}
