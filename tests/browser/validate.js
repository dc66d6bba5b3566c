// Khronos glTF validator on one file: node validate.js FILE.glb -> the report's issues as JSON
'use strict';
const fs = require('fs');
const validator = require('gltf-validator');
const file = process.argv[2];
validator.validateBytes(new Uint8Array(fs.readFileSync(file)), { maxIssues: 200 })
  .then((report) => { process.stdout.write(JSON.stringify({ issues: report.issues, info: report.info }) + '\n'); })
  .catch((e) => { process.stderr.write(String(e) + '\n'); process.exit(1); });
