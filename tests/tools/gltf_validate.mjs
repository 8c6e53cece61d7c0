// Validates glTF/GLB files with the Khronos glTF validator and prints one JSON report per file.
// Usage: node tests/tools/gltf_validate.mjs FILE [FILE ...]
// Output (stdout): [{"file", "numErrors", "numWarnings", "numInfos", "issues": [{code, severity, message, pointer}]}]
import fs from 'node:fs';
import path from 'node:path';
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);
const validator = require('gltf-validator');

async function validate(file) {
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 200,
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
      fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) => {
        if (err) reject(err.toString()); else resolve(new Uint8Array(data));
      });
    }),
  });
  const issues = report.issues;
  return {
    file,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    issues: issues.messages.map((m) => ({ code: m.code, severity: m.severity, message: m.message, pointer: m.pointer })),
  };
}

const files = process.argv.slice(2);
const reports = [];
for (const file of files) {
  try {
    reports.push(await validate(file));
  } catch (err) {
    // A rejection means the validator could not even recognise the input: count it as an error.
    reports.push({ file, numErrors: 1, numWarnings: 0, numInfos: 0, issues: [{ code: 'UNREADABLE', severity: 0, message: String(err) }] });
  }
}
process.stdout.write(JSON.stringify(reports));
