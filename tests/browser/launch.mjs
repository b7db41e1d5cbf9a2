// Debian's chromium, as every browser test starts it (no sandbox in containers, no network
// of its own beyond the page under test).
import { chromium } from 'playwright-core';

export function launch() {
  return chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
           '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
}

// The two screens the pages are tried on: a 1280×800 desktop and a 375×667 phone (touch, at
// twice the pixels).
export const SCREENS = { desktop: { width: 1280, height: 800 }, phone: { width: 375, height: 667 } };

export function openScreen(browser, name) {
  return browser.newContext(name === 'phone'
    ? { viewport: SCREENS.phone, deviceScaleFactor: 2, isMobile: true, hasTouch: true }
    : { viewport: SCREENS.desktop });
}
