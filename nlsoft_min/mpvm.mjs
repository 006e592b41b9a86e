// Runs MicroPython code in the official WebAssembly build (npm:
// @micropython/micropython-webassembly-pyscript) for nlsoft_min/mpvm.py.
// argv[2]: path of the package's micropython.mjs. stdin: JSON {files: {path: text or {base64}},
// cwd, code, heap_bytes}. The program's print() goes to stdout; an uncaught Python
// exception goes to stderr with its traceback and the exit status is 1.
import { readFileSync } from "node:fs";
import { pathToFileURL } from "node:url";

const { loadMicroPython } = await import(pathToFileURL(process.argv[2]).href);
const job = JSON.parse(readFileSync(0, "utf8"));
const mp = await loadMicroPython({
  heapsize: job.heap_bytes,
  stdout: (line) => process.stdout.write(line + "\n"),
  stderr: (line) => process.stderr.write(line + "\n"),
});
for (const [path, text] of Object.entries(job.files)) {
  const parts = path.split("/").filter((p) => p);
  let dir = "";
  for (const part of parts.slice(0, -1)) {
    dir += "/" + part;
    if (!mp.FS.analyzePath(dir).exists) mp.FS.mkdir(dir);
  }
  // a file's bytes arrive as {base64}, its text as a string
  mp.FS.writeFile(path, typeof text === "string" ? text : Buffer.from(text.base64, "base64"));
}
try {
  mp.runPython(`import os, sys\nos.chdir(${JSON.stringify(job.cwd)})\nsys.path.insert(0, ${JSON.stringify(job.cwd)})\n`);
  mp.runPython(job.code);
} catch (err) {
  process.stderr.write(String(err.message || err) + "\n");
  process.exit(1);
}
