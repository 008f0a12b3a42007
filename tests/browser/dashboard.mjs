// Drives the urvc dashboard in Debian's headless Chromium through playwright-core and prints
// what the page shows as JSON (tests/dashboard.rs holds it to the service's own answers).
// Usage: node dashboard.mjs BASE_URL SCREENSHOT.png
import { args, withBrowser } from "./chromium.mjs";

const { base, screenshot } = args("dashboard.mjs");
const out = { pageErrors: [], consoleErrors: [] };
// Polls still in flight when the browser closes are aborted; those are not the page's errors.
let closing = false;
await withBrowser(async ctx => {
  try {
    const page = ctx.pages()[0] ?? await ctx.newPage();
    page.setDefaultTimeout(30000);
    page.on("pageerror", e => out.pageErrors.push(String(e)));
    page.on("console", m => { if (m.type() === "error") out.consoleErrors.push(m.text() + " @ " + (m.location().url || "")); });
    // Chromium reports a fetch answered 304 (no body) as aborted after its response: not a failure.
    const notModified = new Set();
    page.on("response", r => { if (r.status() === 304) notModified.add(r.request()); });
    page.on("requestfailed", r => { if (!closing && !notModified.has(r)) out.consoleErrors.push("request failed: " + r.url() + " " + (r.failure()?.errorText ?? "")); });
    await page.goto(base + "/");
    await page.waitForSelector("body[data-ready='1']");
    await page.waitForSelector("#stats td[data-stat]");
    await page.waitForSelector("#episodes tbody tr[data-episode]");
    await page.waitForSelector("#history .uplot");

    const text = id => page.$eval("#" + id, e => e.textContent);
    out.glance = {
      episodes: await text("glance-episodes"), frames: await text("glance-frames"),
      version: await text("glance-version"), engine: await text("glance-engine"),
      queue: await text("glance-queue"), rate: await text("glance-rate"),
    };
    out.task = await page.$eval("#task", e => e.value);
    out.tasks = await page.$$eval("#task option", os => os.map(o => o.value));
    out.stats = await page.$$eval("#stats td[data-stat]", tds => tds.map(td => ({ key: td.dataset.stat, value: JSON.parse(td.dataset.value), text: td.textContent })));
    out.historyCharts = await page.$$eval("#history .chart", cs => cs.map(c => c.dataset.chart));
    const rows = () => page.$$eval("#episodes tbody tr[data-episode]", trs => trs.map(tr => ({
      id: tr.dataset.episode, mac: tr.querySelector("[data-col=mean_abs_correction]").textContent,
      neg: tr.querySelector("[data-col=neg_adv_frac]").textContent })));
    out.episodesDefault = await rows();
    // Sort by mean |ĝ − g| (the default is descending; one click makes it ascending).
    await page.click("#episodes th[data-sort=mean_abs_correction]");
    out.episodesAscending = await rows();
    await page.click("#episodes th[data-sort=mean_abs_correction]");

    // The task selector: another task's figures replace the first's.
    const other = out.tasks.find(t => t !== out.task);
    if (other) {
      await page.selectOption("#task", other);
      await page.waitForFunction(t => document.getElementById("task-name").textContent === t, other);
      await page.waitForSelector(`#episodes[data-task="${other}"] tbody tr[data-episode]`);
      out.otherTask = other;
      out.otherStats = await page.$$eval("#stats td[data-stat]", tds => tds.map(td => ({ key: td.dataset.stat, value: JSON.parse(td.dataset.value) })));
      out.otherEpisodes = await page.$$eval("#episodes tbody tr[data-episode]", trs => trs.map(tr => tr.dataset.episode));
      await page.selectOption("#task", out.task);
      await page.waitForSelector(`#episodes[data-task="${out.task}"] tbody tr[data-episode]`);
    }

    // Open the episode where time lied most, then click a frame in its plot.
    const first = out.episodesDefault[0].id;
    out.episode = first;
    await page.click(`#episodes tbody tr[data-episode="${first}"]`);
    await page.waitForSelector(`#ep-plot[data-episode="${first}"] .u-over`);
    const over = await page.$("#ep-plot .u-over");
    // The verdict banners above may push the plot below the fold: a click must see it.
    await over.scrollIntoViewIfNeeded();
    const box = await over.boundingBox();
    await page.mouse.move(box.x + box.width * 0.45, box.y + box.height / 2);
    await page.mouse.click(box.x + box.width * 0.45, box.y + box.height / 2);
    await page.waitForSelector("#matches tbody tr[data-match]");
    out.frameName = await text("frame-name");
    out.frameUsed = await text("frame-used");
    out.frameCorrected = await text("frame-corrected");
    out.matches = await page.$$eval("#matches tbody tr[data-match]", trs => trs.map(tr => ({
      episode: tr.dataset.match, similarity: Number(tr.dataset.similarity), g: Number(tr.dataset.g), used: tr.dataset.used === "true" })));
    await page.waitForTimeout(300);
    await page.screenshot({ path: screenshot, fullPage: true });
  } finally {
    closing = true;
  }
});
console.log(JSON.stringify(out));
