// Screenshot of a real viewer rendering a usview MCAP, offline: serves the Rerun web viewer
// (npm @rerun-io/web-viewer, which imports MCAP files) and the file on loopback, opens them in
// headless Chromium (Debian's, driven by puppeteer-core) with the software rasterizer, waits, and
// saves a PNG. Set-up (once; outside the repository):
//   apt-get install chromium
//   mkdir -p ~/.cache/usview/viewer && cd ~/.cache/usview/viewer && echo '{"private":true}' > package.json
//   npm install @rerun-io/web-viewer@0.33.0 puppeteer-core@24.43.1
// Usage: node scripts/viewer_screenshot.cjs ~/.cache/usview/viewer/node_modules RUN.mcap OUT.png [wait_s]
"use strict";
const http = require("node:http");
const fs = require("node:fs");
const path = require("node:path");
const { createRequire } = require("node:module");
const [nm, mcap, outPng, waitS] = process.argv.slice(2);
if (!nm || !mcap || !outPng) {
  console.error("usage: node viewer_screenshot.cjs VIEWER_NODE_MODULES FILE.mcap OUT.png [wait_s]");
  process.exit(2);
}
const req = createRequire(path.join(path.resolve(nm), "_"));
const puppeteer = req("puppeteer-core");
const viewerDir = path.join(path.resolve(nm), "@rerun-io/web-viewer");
const page = `<!doctype html><html><body style="margin:0;background:#000">
<script type="module">
import { WebViewer } from "/viewer/index.js";
const v = new WebViewer();
window.__viewer = v;
await v.start(location.origin + "/run.mcap", document.body, { width: "1600px", height: "1000px", hide_welcome_screen: true, render_backend: "webgl" });
window.__started = true;
</script></body></html>`;
const types = { ".js": "text/javascript", ".wasm": "application/wasm", ".mcap": "application/octet-stream" };
const server = http.createServer((rq, rs) => {
  const u = decodeURIComponent(new URL(rq.url, "http://x").pathname);
  let file = null;
  if (u === "/") { rs.writeHead(200, { "content-type": "text/html" }); return rs.end(page); }
  if (u === "/run.mcap") file = path.resolve(mcap);
  if (u.startsWith("/viewer/")) {
    file = path.join(viewerDir, u.slice("/viewer/".length));
    if (!fs.existsSync(file) && fs.existsSync(file + ".js")) file += ".js";
  }
  if (!file || !fs.existsSync(file)) { rs.writeHead(404); return rs.end(); }
  const ext = path.extname(file);
  rs.writeHead(200, { "content-type": types[ext] || "application/octet-stream" });
  fs.createReadStream(file).pipe(rs);
});
server.listen(0, "127.0.0.1", async () => {
  const port = server.address().port;
  const browser = await puppeteer.launch({
    executablePath: "/usr/bin/chromium",
    headless: true,
    args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--window-size=1600,1000"],
  });
  const p = await browser.newPage();
  p.on("console", (m) => {
    if (m.type() === "error") console.log("console:", m.text());
  });
  p.on("pageerror", (e) => console.log("pageerror:", e.message));
  await p.setViewport({ width: 1600, height: 1000 });
  await p.goto(`http://127.0.0.1:${port}/`);
  await new Promise((r) => setTimeout(r, 1000 * Number(waitS || 40)));
  await p.screenshot({ path: outPng });
  await browser.close();
  server.close();
});
