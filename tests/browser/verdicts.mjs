// Opens the urvc dashboard in Debian's headless Chromium (playwright-core) on a corpus whose
// tasks have their verdicts, and prints as JSON what the top of the page says: each task's
// banner (with its engine line), the episode the page opened by itself, and the ticks of the version and frame axes.
// Usage: node verdicts.mjs BASE_URL SCREENSHOT.png
import { args, withBrowser } from "./chromium.mjs";

const { base, screenshot } = args("verdicts.mjs");
const out = { pageErrors: [] };
await withBrowser(async ctx => {
  const page = ctx.pages()[0] ?? await ctx.newPage();
  page.setDefaultTimeout(30000);
  page.on("pageerror", e => out.pageErrors.push(String(e)));
  await page.goto(base + "/");
  await page.waitForSelector("body[data-ready='1']");
  await page.waitForFunction(() => document.querySelectorAll("#verdicts section[data-informative='true'], #verdicts section[data-informative='false']").length >= 2);
  await page.waitForSelector("#ep-plot[data-episode] .u-over");
  await page.waitForSelector("#history .uplot[data-xticks]");
  out.firstSection = await page.$eval("main", m => m.firstElementChild.id);
  out.banners = await page.$$eval("#verdicts section", ss => ss.map(s => ({
    task: s.dataset.task, informative: s.dataset.informative, word: s.querySelector(".word").textContent,
    reason: s.querySelector(".reason").textContent, engine: s.querySelector(".engine")?.textContent ?? null, tips: [...s.querySelectorAll("ul.try li")].map(li => li.textContent) })));
  out.task = await page.$eval("#task", e => e.value);
  out.openedEpisode = await page.$eval("#ep-plot", e => e.dataset.episode);
  out.versionTicks = await page.$$eval("#history .uplot[data-xticks]", us => us.map(u => JSON.parse(u.dataset.xticks)));
  out.frameTicks = await page.$eval("#ep-plot .uplot", u => JSON.parse(u.dataset.xticks || "[]"));
  await page.screenshot({ path: screenshot, fullPage: true });
});
console.log(JSON.stringify(out));
