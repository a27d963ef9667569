// Validate a .gltf file with the Khronos glTF-Validator (npm package gltf-validator).
// usage: node gltf_validate.js FILE.gltf   (NODE_PATH must reach gltf-validator)
// prints the validator's JSON report; exit status 0.
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');
const file = process.argv[2];
const data = new Uint8Array(fs.readFileSync(file));
validator.validateBytes(data, {
  uri: file,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.join(path.dirname(file), decodeURIComponent(uri)), (err, d) => {
      if (err) reject(err.toString()); else resolve(new Uint8Array(d));
    });
  }),
}).then((report) => {
  console.log(JSON.stringify(report));
}).catch((e) => { console.error(String(e)); process.exit(3); });
