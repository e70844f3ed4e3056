// The viewer page: reads the data it was served with, then either draws the embedded result
// (viewer.html of `scatterdet detect`) or offers the upload form (GET /viewer of the service).

import { boxSourceLine, readEmbedded, resultOfEmbedded } from "./payload.js";
import { createSceneView } from "./scene3d.js";
import { FrameStrip } from "./frames.js";
import { ViewState } from "./state.js";
import { DetectionTable } from "./table.js";
import { wireUpload } from "./upload.js";

const $ = (id) => document.getElementById(id);

function classToggles(constants, state) {
  const box = $("classes");
  box.replaceChildren();
  constants.classes.forEach((name, id) => {
    const label = document.createElement("label");
    const input = document.createElement("input");
    input.type = "checkbox";
    input.checked = !state.hidden.has(id);
    input.dataset.classId = String(id);
    input.name = `class-${name}`;
    input.addEventListener("change", () => state.toggleClass(id, input.checked));
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = `rgb(${constants.class_colors[id].join(", ")})`;
    const count = document.createElement("span");
    count.className = "count";
    label.append(input, sw, document.createTextNode(name), count);
    box.appendChild(label);
  });
}

function showFatal(text) {
  const p = $("problem");
  p.textContent = text;
  p.hidden = false;
  $("upload").hidden = false;
  $("upload-form").hidden = true;
}

function start() {
  let data;
  try {
    data = readEmbedded(document);
  } catch (err) {
    showFatal(`This viewer page cannot be shown: ${err.message}`);
    return;
  }
  const state = new ViewState(data.threshold ?? 0.2);
  const slider = $("threshold");
  slider.defaultValue = slider.value = String(state.threshold);
  const sliderText = $("threshold-value");
  slider.addEventListener("input", () => state.set({ threshold: Number(slider.value) }));
  classToggles(data, state);
  $("plain-color").addEventListener("change", (e) => state.set({ plainPoints: e.target.checked }));
  $("show-cameras").addEventListener("change", (e) => state.set({ showCameras: e.target.checked }));
  $("show-meshes").addEventListener("change", (e) => state.set({ showMeshes: e.target.checked }));

  const view = createSceneView($("view3d"), data);
  const strip = new FrameStrip($("frames"), data);
  const table = new DetectionTable($("table"), $("empty"), data);
  const pick = (index) => (index === null ? state.set({ selected: null }) : state.select(index));
  for (const v of [view, strip, table]) if (v) v.onPick = pick;
  $("top-view").addEventListener("click", () => view && view.topView());
  $("reset-view").addEventListener("click", () => view && view.resetView());

  window.scatterdetViewer = { state, view, strip, table }; // for tests and the console
  let result = null;
  state.subscribe((s) => {
    sliderText.value = s.threshold.toFixed(2);
    document.body.dataset.selected = s.selected === null ? "" : String(s.selected);
    if (!result) return;
    if (view) view.update(s);
    strip.update(s);
    table.update(s);
    const shown = result.detections.filter((d) => s.shows(d)).length;
    $("summary").textContent = `${shown} of ${result.detections.length} detections shown, `
      + `${result.scores.length} points, ${result.frames.length} keyframes`;
    for (const input of $("classes").querySelectorAll("input")) {
      const id = Number(input.dataset.classId);
      const n = result.detections.filter((d) => d.classId === id && d.score >= s.threshold).length;
      input.parentElement.querySelector(".count").textContent = ` (${n})`;
    }
  });

  const show = (r) => {
    result = r;
    $("title").textContent = r.title ? `ScatterDet: ${r.title}` : "ScatterDet";
    $("meshes-toggle").hidden = r.meshes.length === 0;
    $("box-source").textContent = boxSourceLine(r.boxSource);
    state.selected = null;
    if (view) view.setResult(r);
    strip.setResult(r).then(() => strip.update(state));
    table.setResult(r);
    state.notify();
    document.body.dataset.ready = "true";
  };

  if (data.mode === "upload") {
    $("upload").hidden = false;
    wireUpload($("upload-form"), data.classes, show,
               { problem: $("problem"), status: $("status"), button: $("detect-button") });
    state.notify();
    document.body.dataset.ready = "form";
    return;
  }
  try {
    show(resultOfEmbedded(data));
  } catch (err) {
    showFatal(`This viewer page's result cannot be shown: ${err.message}`);
  }
}

start();
