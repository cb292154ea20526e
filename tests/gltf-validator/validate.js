#!/usr/bin/env node
// Validates glTF files with the Khronos glTF-Validator (the version package-lock.json pins) and
// prints one line per file: its name, the counts of errors, warnings, infos and hints, then every
// error and warning. External files (a .gltf's .bin and images) are read beside the file.
// Exit status: 0 when no file has an error or a warning, 1 otherwise, 2 on a failure to run.
//
//   node tests/gltf-validator/validate.js out.glb scene.gltf ...
'use strict';
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

async function validate(file) {
    const bytes = new Uint8Array(fs.readFileSync(file));
    return validator.validateBytes(bytes, {
        uri: path.basename(file),
        maxIssues: 0,
        writeTimestamp: false,
        externalResourceFunction: (uri) =>
            fs.promises.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
    });
}

async function main(files) {
    if (files.length === 0) {
        console.error('usage: validate.js FILE...');
        return 2;
    }
    console.log(`glTF-Validator ${validator.version()}`);
    let status = 0;
    for (const file of files) {
        const { issues } = await validate(file);
        console.log(
            `${file}: ${issues.numErrors} errors, ${issues.numWarnings} warnings, ${issues.numInfos} infos, ${issues.numHints} hints`,
        );
        for (const m of issues.messages.filter((m) => m.severity <= 1)) {
            console.log(`  ${m.severity === 0 ? 'error' : 'warning'} ${m.code} at ${m.pointer || m.offset}: ${m.message}`);
        }
        if (issues.numErrors + issues.numWarnings > 0) {
            status = 1;
        }
    }
    return status;
}

main(process.argv.slice(2)).then(
    (status) => process.exit(status),
    (e) => {
        console.error(`validate.js: ${e}`);
        process.exit(2);
    },
);
