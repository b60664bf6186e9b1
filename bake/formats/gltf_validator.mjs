// Validate glTF/GLB files with the Khronos glTF-Validator (npm `gltf-validator`); print each JSON report on
// a line of its own. Usage: node gltf_validator.mjs PACKAGE_DIR FILE... (PACKAGE_DIR: the package's folder,
// wherever it was installed: `bake.gltf_validator.find`).
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [pkg, ...files] = process.argv.slice(2);
const validator = createRequire(path.join(path.resolve(pkg), "package.json"))(path.resolve(pkg));
for (const file of files) {
  const data = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 1000,
    externalResourceFunction: (uri) =>
      readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
  process.stdout.write(JSON.stringify(report) + "\n");
}
