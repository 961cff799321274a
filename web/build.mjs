// Builds the page into dist/ (app.js bundled by esbuild, index.html and style.css copied), or
// with --tests the unit tests into dist-test/ for `node --test`.
import { build } from "esbuild";
import { cpSync, mkdirSync, readdirSync, rmSync } from "node:fs";

const here = new URL(".", import.meta.url).pathname;
if (process.argv.includes("--tests")) {
  rmSync(`${here}dist-test`, { recursive: true, force: true });
  const tests = readdirSync(`${here}test`).filter((f) => f.endsWith(".test.ts")).map((f) => `${here}test/${f}`);
  await build({ entryPoints: tests, bundle: true, platform: "node", format: "esm", outdir: `${here}dist-test`, outExtension: { ".js": ".mjs" }, logLevel: "warning" });
} else {
  rmSync(`${here}dist`, { recursive: true, force: true });
  mkdirSync(`${here}dist`, { recursive: true });
  await build({ entryPoints: [`${here}src/main.ts`], bundle: true, format: "iife", target: "es2022", minify: true, sourcemap: true, outfile: `${here}dist/app.js`, logLevel: "warning" });
  cpSync(`${here}static`, `${here}dist`, { recursive: true });
}
