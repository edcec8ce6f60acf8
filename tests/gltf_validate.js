// Khronos glTF validator on one file: prints its report's issues as JSON, for tests/test_rigs.py.
const fs = require("fs");
const validator = require("gltf-validator");
const data = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(data, { maxIssues: 100 }).then((report) => {
  console.log(JSON.stringify({ issues: report.issues, info: report.info }));
}).catch((e) => { console.error(String(e)); process.exit(2); });
