// The served page's form: images and a cameras.json go to POST /detect (the contract of
// docs/SERVICE.md), with the API key given in the form, and the answer is shown; a refusal
// of the service (a 401 for a missing or wrong key too) is shown as its problem document's
// text.

import { resultOfResponse } from "./payload.js";

/** File names in natural order: 2.png before 10.png. */
export function naturalOrder(files) {
  const collator = new Intl.Collator(undefined, { numeric: true, sensitivity: "base" });
  return [...files].sort((a, b) => collator.compare(a.name, b.name));
}

/** The text shown for a refused request: status, title, detail and where. */
export async function problemText(response) {
  const type = response.headers.get("content-type") || "";
  let body = null;
  let raw = "";
  try {
    raw = await response.text();
    if (type.includes("json")) body = JSON.parse(raw);
  } catch {
    body = null;
  }
  if (!body || typeof body !== "object") {
    return `${response.status} ${response.statusText}${raw ? `: ${raw.slice(0, 500)}` : ""}`;
  }
  const lines = [`${body.status || response.status} ${body.title || response.statusText}`];
  if (body.detail) lines.push(body.detail);
  const where = ["frame", "field", "limit", "limit_value", "actual", "retry_after"]
    .filter((k) => body[k] !== undefined && body[k] !== null)
    .map((k) => `${k}: ${body[k]}`);
  if (where.length) lines.push(where.join(", "));
  return lines.join("\n");
}

/** The headers of the upload: JSON wanted, and the API key, when one is given, as a bearer
 * token (docs/SERVICE.md, API keys). The key stays in the form; nothing stores it. */
function requestHeaders(key) {
  const headers = { Accept: "application/json" };
  const token = (key || "").trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  return headers;
}

async function imageSize(file) {
  const src = URL.createObjectURL(file);
  const img = new Image();
  img.src = src;
  try {
    await img.decode();
  } catch {
    return { name: file.name, src, width: 0, height: 0 };
  }
  return { name: file.name, src, width: img.naturalWidth, height: img.naturalHeight };
}

/**
 * Wires the form. classes: the served model's class list; show(result): draws an answer;
 * ui: {problem, status, button} elements.
 */
export function wireUpload(form, classes, show, ui) {
  const framesInput = form.querySelector("#frames-input");
  const camerasInput = form.querySelector("#cameras-input");
  const scoreInput = form.querySelector("#score-input");
  const boxesInput = form.querySelector("#boxes-input");
  const keyInput = form.querySelector("#key-input");

  const fail = (text) => {
    ui.problem.textContent = text;
    ui.problem.hidden = false;
    ui.status.textContent = "";
  };

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    ui.problem.hidden = true;
    const files = naturalOrder(framesInput.files);
    const camerasFile = camerasInput.files[0];
    if (!files.length) return fail("Choose the frames (JPEG or PNG images) first.");
    if (!camerasFile) return fail("Choose the cameras.json that goes with the frames.");
    const body = new FormData();
    for (const f of files) body.append("frames", f, f.name);
    body.append("cameras", camerasFile, camerasFile.name);
    body.append("return_points", "true");
    body.append("use_2d_boxes", boxesInput.checked ? "true" : "false");
    if (scoreInput.value !== "") body.append("score_threshold", scoreInput.value);

    ui.button.disabled = true;
    ui.status.textContent = `detecting in ${files.length} frames…`;
    const t0 = performance.now();
    try {
      let response;
      try {
        response = await fetch(new URL("detect", document.baseURI), {
          method: "POST", body, headers: requestHeaders(keyInput.value),
        });
      } catch (err) {
        return fail(`The service could not be reached: ${err.message}`);
      }
      if (!response.ok) return fail(await problemText(response));
      const answer = await response.json();
      const cameras = JSON.parse(await camerasFile.text());
      const uploads = await Promise.all(files.map(imageSize));
      show(resultOfResponse(answer, classes, uploads, cameras));
      ui.status.textContent = `answered in ${((performance.now() - t0) / 1000).toFixed(1)} s`;
    } catch (err) {
      fail(`The answer could not be shown: ${err.message}`);
    } finally {
      ui.button.disabled = false;
    }
  });
}
