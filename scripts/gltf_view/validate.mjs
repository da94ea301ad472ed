// Validate a glTF/GLB file with the Khronos glTF-Validator and print a JSON summary.
//
//   node validate.mjs FILE.glb [--max-issues N]
//
// Prints {"errors", "warnings", "infos", "hints", "messages": [{code, severity, pointer, message}]}
// on stdout; exits 0 when the file has no errors, 1 when it has, 2 when it cannot be read.
import { readFileSync } from "node:fs";
import { basename } from "node:path";
import validator from "gltf-validator";

const SEVERITY = ["error", "warning", "info", "hint"];

async function main(argv) {
  const file = argv[0];
  if (!file) {
    console.error("usage: node validate.mjs FILE.glb [--max-issues N]");
    return 2;
  }
  const maxIndex = argv.indexOf("--max-issues");
  const maxIssues = maxIndex >= 0 ? Number(argv[maxIndex + 1]) : 100;
  let bytes;
  try {
    bytes = new Uint8Array(readFileSync(file));
  } catch (error) {
    console.error(`cannot read ${file}: ${error.message}`);
    return 2;
  }
  const report = await validator.validateBytes(bytes, { uri: basename(file), maxIssues });
  const issues = report.issues;
  const summary = {
    errors: issues.numErrors,
    warnings: issues.numWarnings,
    infos: issues.numInfos,
    hints: issues.numHints,
    messages: issues.messages.map((m) => ({
      code: m.code, severity: SEVERITY[m.severity], pointer: m.pointer, message: m.message,
    })),
  };
  console.log(JSON.stringify(summary, null, 2));
  return summary.errors === 0 ? 0 : 1;
}

process.exitCode = await main(process.argv.slice(2));
