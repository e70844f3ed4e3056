// Builds dist/viewer.html: src/page.html with the bundled viewer script (three.js included)
// inlined, so that the page needs no network and no other file. The Python side
// (sdk/viewer.py) fills in the data placeholder, once per page it writes or serves.
import { readFileSync, writeFileSync, mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { build } from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const SCRIPT_SLOT = "<!--SCATTERDET_SCRIPT-->";
const DATA_SLOT = "/*SCATTERDET_DATA*/";

function countOf(text, token) {
  return text.split(token).length - 1;
}

const bundled = await build({
  entryPoints: [join(here, "src", "main.js")],
  bundle: true,
  format: "iife",
  minify: true,
  target: ["es2020"],
  legalComments: "eof",
  write: false,
  logLevel: "warning",
});
const code = bundled.outputFiles[0].text;
if (/<\/script/i.test(code)) {
  throw new Error("the bundle holds '</script', which would end the inline script early");
}
if (countOf(code, DATA_SLOT) !== 0) {
  throw new Error(`the bundle holds the data placeholder ${DATA_SLOT}`);
}
const page = readFileSync(join(here, "src", "page.html"), "utf8");
for (const slot of [SCRIPT_SLOT, DATA_SLOT]) {
  if (countOf(page, slot) !== 1) {
    throw new Error(`src/page.html must hold ${slot} exactly once`);
  }
}
const html = page.replace(SCRIPT_SLOT, () => `<script>${code}</script>`);
mkdirSync(join(here, "dist"), { recursive: true });
writeFileSync(join(here, "dist", "viewer.html"), html);
console.log(`dist/viewer.html: ${(html.length / 1024).toFixed(0)} KiB`);
