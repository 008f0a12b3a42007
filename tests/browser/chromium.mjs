// What the drivers share: their arguments, and Debian's Chromium launched headless through
// playwright-core with the flags of ../shared/RECIPES.md (no sandbox as root, no GPU,
// nothing that reaches for the network on its own), in a throwaway profile.
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

/// BASE_URL and SCREENSHOT.png from the command line, or exit 2 with the usage.
export function args(script) {
  const [base, screenshot] = process.argv.slice(2);
  if (!base || !screenshot) {
    console.error(`usage: node ${script} BASE_URL SCREENSHOT.png`);
    process.exit(2);
  }
  return { base, screenshot };
}

/// Runs `body(ctx)` in a fresh browser context and closes it (and its profile) after.
export async function withBrowser(body) {
  const profile = mkdtempSync(join(tmpdir(), "urvc-chromium-"));
  const ctx = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.URVC_CHROMIUM || "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1400, height: 1300 },
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync"],
  });
  try {
    return await body(ctx);
  } finally {
    await ctx.close();
    rmSync(profile, { recursive: true, force: true });
  }
}
