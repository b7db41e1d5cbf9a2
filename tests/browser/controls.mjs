// Every control a person can see on the page, and whether it does something: a visible link must
// have an address, and a visible button must submit a form or have a handler for a press on
// itself or on an element around it (asked of Chromium's DevTools, which knows every listener
// the page's scripts added). Used on every page of the
// flow: a button that does nothing (the remote teacher's "Continue" once) is a test failure.
// `dead(page)` returns a description of each control that does nothing.

const PRESS = ['click', 'pointerdown', 'pointerup', 'mousedown', 'mouseup', 'touchstart', 'touchend', 'keydown'];

export async function dead(page) {
  const cdp = await page.context().newCDPSession(page);
  const out = [];
  const controls = await page.$$('a, button, [role=button], input[type=submit], input[type=button]');
  for (const c of controls) {
    if (!(await c.isVisible())) continue;
    const what = await c.evaluate(e => ({
      tag: e.tagName.toLowerCase(),
      text: (e.textContent || e.value || e.getAttribute('aria-label') || '').trim().slice(0, 40),
      href: e.tagName === 'A' ? e.getAttribute('href') : null,
      submits: !!e.form && (e.type === 'submit' || (e.tagName === 'BUTTON' && !e.getAttribute('type'))),
      disabled: !!e.disabled,
    }));
    const name = `${what.tag} "${what.text}"`;
    if (what.disabled) continue;
    // A link must lead somewhere (it is not fetched here: a page of the flow may count its
    // visit, as the completion page does; the flow itself follows the links it needs).
    if (what.tag === 'a') {
      if (!what.href || what.href === '#' || what.href.startsWith('javascript:')) out.push(`${name}: a link to nowhere`);
      continue;
    }
    if (what.submits) continue;
    // A handler on the control, or on an element around it or the document (the page delegates
    // some presses). Not the window's: Playwright listens there itself.
    const around = await c.evaluate(e => {
      const chain = [];
      for (let n = e; n; n = n.parentNode) chain.push(n);
      window.__controls = chain;
      return chain.length;
    });
    let found = false;
    for (let i = 0; i < around && !found; i++) {
      const { result } = await cdp.send('Runtime.evaluate', { expression: `window.__controls[${i}]` });
      const { listeners } = await cdp.send('DOMDebugger.getEventListeners', { objectId: result.objectId });
      // On the control itself any press counts; around it, only a pointer's (a key handler on
      // the whole document is the page's shortcuts, not this button's).
      found = listeners.some(l => PRESS.includes(l.type) && (i === 0 || l.type !== 'keydown'));
    }
    await page.evaluate(() => { delete window.__controls; });
    if (!found) out.push(`${name}: no handler for a press`);
  }
  await cdp.detach();
  return out;
}
