// The page of the Img2CADSeq endpoint: upload, show every candidate, download the files.
"use strict";

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v; else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

function options() {
  const form = new FormData();
  for (const name of ["candidates", "seed", "steps", "size_mm"]) {
    const value = $(name).value.trim();
    if (value !== "") form.append(name, value);
  }
  return form;
}

function showResult(item, file) {
  const box = el("div", { class: "result", "data-filename": item.filename || file.name });
  box.append(el("h2", {}, item.filename || file.name));
  if (item.error) {
    box.classList.add("error");
    box.append(el("p", { class: "message" }, item.error));
    return box;
  }
  const row = el("div", { class: "row" });
  const input = el("div", { class: "input" });
  if (item.files.input) input.append(el("img", { src: item.files.input, alt: "input" }));
  else input.append(el("div", { class: "cand" }, item.scan ? `scan (${item.format}, ${item.scan.triangles} triangles)`
                                                     : `point file (${item.format})`));
  input.append(el("div", {}, item.views > 1 ? `input (1 of ${item.views} views)` : "input"));
  row.append(input);
  for (const c of item.candidates) {
    const cell = el("div", { class: "cand" + (c.rank === 0 && c.valid ? " best" : ""), "data-rank": c.rank });
    if (c.valid) cell.append(el("img", { src: c.preview, alt: `candidate ${c.rank}` }));
    else cell.append(el("div", { class: "invalid" }, c.reason));
    cell.append(el("div", {}, `#${c.rank}` + (c.valid ? ` CD ${c.chamfer.toFixed(4)}` : " invalid")));
    row.append(cell);
  }
  box.append(row);
  const links = el("p", { class: "downloads" });
  if (item.best) {
    links.append(el("a", { href: item.files.step, download: "", class: "step" }, "STEP"),
                 el("a", { href: item.files.json, download: "" }, "DeepCAD JSON"),
                 el("a", { href: item.files.cadquery, download: "" }, "CadQuery script"),
                 el("a", { href: item.files.mesh, download: "" }, "STL mesh"),
                 el("a", { href: item.files.points, download: "" }, "point cloud (PLY)"),
                 el("a", { href: item.files.sheet, target: "_blank" }, "all candidates"));
    links.append(el("span", {}, `units: ${item.units}`));
    const skipped = (item.framing || []).filter((f) => f.warning);
    if (skipped.length) links.append(el("span", { class: "warning" }, skipped[0].warning));
  } else {
    links.append("no valid candidate" + (item.export_error ? `: ${item.export_error}` : ""));
  }
  box.append(links);
  return box;
}

async function submit(event) {
  event.preventDefault();
  const files = Array.from($("files").files);
  if (!files.length) { $("status").textContent = "choose at least one file"; return; }
  const form = options();
  const views = $("views").checked && files.length > 1;  // one part seen from several sides
  const batch = files.length > 1 && !views;
  for (const f of files) form.append(batch ? "files" : "file", f, f.name);
  $("submit").disabled = true;
  $("status").textContent = views ? `reconstructing one part from ${files.length} views...`
                                  : `reconstructing ${files.length} file(s)...`;
  const t0 = performance.now();
  try {
    const response = await fetch(batch ? "/v1/reconstruct/batch" : "/v1/reconstruct", { method: "POST", body: form });
    const body = await response.json();
    const items = batch ? (body.items || [body]) : [body];
    $("results").replaceChildren(...items.map((item, i) => showResult(item, files[i])));
    $("status").textContent = response.ok ? `done in ${((performance.now() - t0) / 1000).toFixed(1)} s`
                                          : `error ${response.status}: ${body.error}`;
  } catch (err) {
    $("status").textContent = `request failed: ${err}`;
  } finally {
    $("submit").disabled = false;
  }
}

async function showModel() {
  try {
    const info = await (await fetch("/v1/model")).json();
    $("model").textContent = `run ${info.run} · profile ${info.profile ?? "unknown"} · ` +
      `${info.sampler.steps} sampler steps · ray ${info.versions.ray} · torch ${info.versions.torch}`;
    $("steps").placeholder = `${info.sampler.steps} (default)`;
  } catch (err) { /* the footer is optional */ }
}

$("upload").addEventListener("submit", submit);
showModel();
