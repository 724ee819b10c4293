// Runs the Khronos glTF validator (npm package gltf-validator, installed here by scripts/setup.sh) on each
// file and prints one line per file: its error, warning, info and hint counts, then every error and warning.
//   node tests/gltf/validate.mjs FILE.gltf|FILE.glb [...]
// Exit status 0 when no file has an error, 1 otherwise, 2 when the validator is not installed.
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const require = createRequire(import.meta.url);
let validator;
try {
  validator = require("gltf-validator");
} catch (e) {
  console.error("validate.mjs: the glTF validator is not installed: run scripts/setup.sh (npm ci --prefix tests/gltf)");
  process.exit(2);
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node tests/gltf/validate.mjs FILE.gltf|FILE.glb [...]");
  process.exit(2);
}
let failed = false;
for (const file of files) {
  const bytes = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 1000,
    externalResourceFunction: (uri) => Promise.reject(new Error("external resource " + uri + " (ours are self-contained)")),
  });
  const n = report.issues;
  console.log(`${file}: ${n.numErrors} errors, ${n.numWarnings} warnings, ${n.numInfos} infos, ${n.numHints} hints ` +
              `(validator ${report.validatorVersion})`);
  for (const m of n.messages)
    if (m.severity <= 1) console.log(`  ${m.severity === 0 ? "error" : "warning"} ${m.code} at ${m.pointer ?? ""}: ${m.message}`);
  if (n.numErrors > 0) failed = true;
}
process.exit(failed ? 1 : 0);
