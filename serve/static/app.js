// The page of the Img2CADSeq endpoint: upload, one card per file (queued, running, done or
// error), the part in 3D with the cloud it came from, its dimensions as a form that
// rebuilds it, and every file to download.
import { PartView } from "/static/viewer.js";

const PARALLEL = 2;  // requests in flight at once; the server queues the rest anyway
// live 3D views at once: a browser keeps only about 16 WebGL contexts, so the views of
// the oldest cards sleep (a button wakes one again)
const MAX_LIVE_VIEWS = 6;
const live = [];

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

// The 3D view of one card, which sleeps when newer cards need the browser's contexts.
class CardView {
  constructor(stage) {
    this.stage = stage;
    this.view = null;
    this.url = null;
    this.cloud = true;
    this.wake = el("button", { type: "button", class: "wake" }, "show in 3D");
    this.wake.addEventListener("click", () => this.show(this.url).catch((err) => showViewError(stage, err)));
  }

  async show(url) {
    this.url = url;
    if (!this.view) {
      while (live.length >= MAX_LIVE_VIEWS) live.shift().sleep();
      this.wake.remove();
      this.view = new PartView(this.stage);
      this.view.showCloud = this.cloud;
      live.push(this);
    }
    await this.view.load(url);
  }

  sleep() {
    this.view.dispose();
    this.view = null;
    this.stage.prepend(this.wake);
  }

  setCloudVisible(visible) {
    this.cloud = visible;
    this.view?.setCloudVisible(visible);
  }
}

// --- a card: one file (or one part seen in several views) ------------------------------

function newCard(name) {
  const card = el("div", { class: "result", "data-filename": name, "data-state": "queued" });
  card.append(el("h2", {}, name, el("span", { class: "state" }, "queued")));
  return card;
}

function setState(card, state, text) {
  card.dataset.state = state;
  card.querySelector(".state").textContent = text || state;
}

function showError(card, message) {
  card.classList.add("error");
  setState(card, "error");
  card.append(el("p", { class: "message" }, message));
}

function downloads(files, cls, title) {
  const links = el("p", { class: cls });
  if (title) links.append(el("strong", {}, title));
  for (const [key, label, extra] of [["step", "STEP", "step"], ["json", "DeepCAD JSON"], ["cadquery", "CadQuery script"],
                                     ["mesh", "STL mesh"], ["glb", "glTF (GLB)"], ["points", "point cloud (PLY)"]]) {
    if (files[key]) links.append(el("a", { href: files[key], download: "", class: extra || key }, label));
  }
  return links;
}

const SVG = "http://www.w3.org/2000/svg";

// the best candidate's silhouette outline at the camera found in the picture, drawn over it
function outlineOver(view) {
  const [w, h] = view.picture_size;
  const svg = document.createElementNS(SVG, "svg");
  svg.setAttribute("class", "outline");
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  const path = document.createElementNS(SVG, "path");
  path.setAttribute("d", view.segments.map(([x0, y0, x1, y1]) => `M${x0} ${y0}L${x1} ${y1}`).join(""));
  path.setAttribute("vector-effect", "non-scaling-stroke");
  svg.append(path);
  return svg;
}

function inputTile(item) {
  const input = el("div", { class: "input" });
  const view = item.picture && item.picture.views[0];
  if (item.files.input && view) {
    const frame = el("div", { class: "picture" }, el("img", { src: item.files.input, alt: "input" }));
    frame.append(outlineOver(view));
    input.append(frame);
    const low = view.iou < 0.5 ? " (low: the part may be mis-framed, or not this part)" : "";
    input.append(el("div", { class: "matched" }, `outline at the camera found: IoU ${view.iou.toFixed(2)}${low}`));
  } else if (item.files.input) input.append(el("img", { src: item.files.input, alt: "input" }));
  else input.append(el("div", { class: "cand" }, item.scan ? `scan (${item.format}, ${item.scan.triangles} triangles)`
                                                     : `point file (${item.format})`));
  input.append(el("div", {}, item.views > 1 ? `input (1 of ${item.views} views)` : "input"));
  return input;
}

function showResult(card, item) {
  setState(card, "done", item.best ? "done" : "done: no valid part");
  const row = el("div", { class: "row" });
  row.append(inputTile(item));
  const cells = [];
  for (const c of item.candidates) {
    const cell = el("div", { class: "cand" + (c.rank === 0 && c.valid ? " best" : ""), "data-rank": c.rank });
    if (c.valid) cell.append(el("img", { src: c.preview, alt: `candidate ${c.rank}` }));
    else cell.append(el("div", { class: "invalid" }, c.reason));
    cell.append(el("div", {}, `#${c.rank}` + (c.valid ? ` CD ${c.chamfer.toFixed(4)}` : " invalid")));
    // a training part retrieved by its point embedding, ranked with the generated ones
    if (c.retrieved) cell.append(el("div", { class: "retrieved", title: c.retrieved }, "retrieved"));
    row.append(cell);
    cells.push([cell, c]);
  }
  card.append(row);
  if (!item.best) {
    card.append(el("p", { class: "downloads" }, "no valid candidate" + (item.export_error ? `: ${item.export_error}` : "")));
    return;
  }
  const work = el("div", { class: "work" });
  const stage = el("div", { class: "stage" });
  work.append(stage);
  card.append(work);
  const view = new CardView(stage);
  if (item.files.input) stage.append(el("img", { class: "inset", src: item.files.input, alt: "what the model saw" }));
  const toggle = el("input", { type: "checkbox", class: "show-cloud" });
  toggle.checked = true;
  toggle.addEventListener("change", () => view.setCloudVisible(toggle.checked));
  stage.append(el("label", { class: "legend" }, toggle, " the cloud it was reconstructed from"));
  const chosen = (cell) => {
    for (const [c] of cells) c.classList.remove("shown");
    cell.classList.add("shown");
  };
  for (const [cell, c] of cells) {
    if (!c.valid) continue;
    cell.classList.add("clickable");
    cell.addEventListener("click", () => {
      chosen(cell);
      view.show(c.rank === 0 ? item.files.glb : c.glb).catch((err) => showViewError(stage, err));
    });
  }
  chosen(cells[0][0]);
  view.show(item.files.glb).catch((err) => showViewError(stage, err));
  work.append(variableForm(item, view, card));
  const links = downloads(item.files, "downloads");
  links.append(el("a", { href: item.files.sheet, target: "_blank" }, "all candidates"),
               el("span", {}, `units: ${item.units}`));
  const skipped = (item.framing || []).filter((f) => f.warning);
  if (skipped.length) links.append(el("span", { class: "warning" }, skipped[0].warning));
  card.append(links);
}

function showViewError(stage, err) {
  stage.append(el("p", { class: "message" }, `the 3D view could not load: ${err}`));
}

// --- the dimensions form: a new part from new values -----------------------------------

// a dimension as a designer writes it (12.8, not 12.8000000000343): the server's text of it
const shown = (v) => v.text || String(v.value);

function variableForm(item, view, card) {
  const form = el("form", { class: "variables" });
  let current = { id: item.id, variables: item.variables || [] };
  const fields = el("div", { class: "fields" });
  const message = el("p", { class: "edit-error", role: "alert" });
  const apply = el("button", { type: "submit" }, "Rebuild with these dimensions");
  form.append(el("h3", {}, "Dimensions"), fields, apply, message);

  const fill = () => {
    fields.replaceChildren();
    const sizes = current.variables.filter((v) => v.kind !== "length");
    const places = current.variables.filter((v) => v.kind === "length");
    const input = (v) => el("label", { title: v.where },
      el("span", {}, `${v.name} (${v.kind}, ${v.unit})`),
      Object.assign(el("input", { type: "number", step: "any", name: v.name, "data-kind": v.kind,
                                  "data-where": v.where, "data-value": String(v.value) }), { value: shown(v) }),
      el("small", {}, v.where));
    for (const v of sizes) fields.append(input(v));
    if (places.length) {
      const more = el("details", {}, el("summary", {}, `positions (${places.length})`));
      for (const v of places) more.append(input(v));
      fields.append(more);
    }
    if (!current.variables.length) fields.append(el("p", {}, "this part has no named dimensions"));
  };
  fill();

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const changed = {};
    for (const v of current.variables) {
      const field = form.querySelector(`input[name="${v.name}"]`);
      const value = Number(field.value);
      if (field.value.trim() === "" || Number.isNaN(value)) { message.textContent = `${v.name}: not a number`; return; }
      // a field left as shown keeps the full value (the form shows it as a designer writes it)
      if (field.value.trim() !== shown(v)) changed[v.name] = value;
    }
    if (!Object.keys(changed).length) { message.textContent = "change a value first"; return; }
    apply.disabled = true;
    message.textContent = "rebuilding...";
    try {
      const response = await fetch(`/v1/results/${current.id}/edit`, {
        method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify({ variables: changed }),
      });
      const body = await response.json();
      if (!response.ok) { message.textContent = body.error; return; }
      await view.show(body.files.glb);
      current = { id: body.id, variables: body.variables };
      fill();
      message.textContent = "";
      card.querySelector(".edited")?.remove();
      card.append(downloads(body.files, "edited", "edited part: "));
    } catch (err) {
      message.textContent = `request failed: ${err}`;
    } finally {
      apply.disabled = false;
    }
  });
  return form;
}

// --- uploading --------------------------------------------------------------------------

async function reconstruct(card, files, views) {
  const form = options();
  for (const f of files) form.append("file", f, f.name);
  setState(card, "running", views ? `running (${files.length} views)` : "running");
  try {
    const response = await fetch("/v1/reconstruct", { method: "POST", body: form });
    const body = await response.json();
    if (!response.ok) showError(card, `error ${response.status}: ${body.error}`);
    else showResult(card, body);
  } catch (err) {
    showError(card, `request failed: ${err}`);
  }
}

async function submit(event) {
  event.preventDefault();
  const files = Array.from($("files").files);
  if (!files.length) { $("status").textContent = "choose at least one file"; return; }
  const views = $("views").checked && files.length > 1;  // one part seen from several sides
  const jobs = views ? [[files[0].name, files]] : files.map((f) => [f.name, [f]]);
  const cards = jobs.map(([name]) => newCard(name));
  $("results").replaceChildren(...cards);
  $("submit").disabled = true;
  const t0 = performance.now();
  let next = 0, finished = 0;
  const progress = () => {
    $("status").textContent = `${finished} of ${jobs.length} done`;
  };
  progress();
  const worker = async () => {
    while (next < jobs.length) {
      const i = next++;
      await reconstruct(cards[i], jobs[i][1], views);
      finished += 1;
      progress();
    }
  };
  await Promise.all(Array.from({ length: Math.min(PARALLEL, jobs.length) }, worker));
  $("status").textContent = `${jobs.length} done in ${((performance.now() - t0) / 1000).toFixed(1)} s`;
  $("submit").disabled = false;
}

async function showModel() {
  try {
    const info = await (await fetch("/v1/model")).json();
    $("model").textContent = `run ${info.name} · profile ${info.profile ?? "unknown"} · ` +
      `${info.sampler.steps} sampler steps · ray ${info.versions.ray} · torch ${info.versions.torch}`;
    $("steps").placeholder = `${info.sampler.steps} (default)`;
  } catch (err) { /* the footer is optional */ }
}

$("upload").addEventListener("submit", submit);
showModel();
