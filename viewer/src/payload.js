// The page's data: the constants and result that sdk/viewer.py embeds, or a POST /detect
// answer, brought to one shape that every view draws from.
//
// result = {
//   detections: [{index, label, classId, score, center[3], size[3], yaw, corners[8][3]}]
//       world frame (z up), metres, radians; highest score first,
//   points: Float32Array (3P) world frame, metres; scores: Float32Array (P) surface scores,
//   frames: [{id, K[3][3] pixels, pose[4][4] camera-to-world, width, height, src}],
//   meshes: [{detection, vertices: Float32Array (3V) world frame, faces: Uint32Array (3T)}],
//   title, warnings: [string],
//   boxSource: where the 2D boxes came from, "given" | "bundle" | "user" | "none" | "" (unknown),
// }

export const FORMAT = "scatterdet-viewer/1";

/** How the page names each box source (DetectionResult.box_source of sdk/detector.py). */
export const BOX_SOURCE_TEXT = {
  given: "given",
  bundle: "the bundle's 2D detector",
  user: "your 2D detector",
  none: "none (whole images)",
};

/** The line that says where a result's 2D boxes came from ("" when the result does not say). */
export function boxSourceLine(source) {
  const text = BOX_SOURCE_TEXT[source];
  return text ? `2D boxes: ${text}` : "";
}

/** Reads the JSON the page was served with; throws with a reason when it is unusable. */
export function readEmbedded(doc) {
  const el = doc.getElementById("scatterdet-data");
  if (!el) throw new Error("the page holds no data element");
  let data;
  try {
    data = JSON.parse(el.textContent);
  } catch (err) {
    throw new Error(`the page's data is not JSON (${err.message})`);
  }
  if (!data || data.format !== FORMAT) {
    throw new Error(`the page's data is not ${FORMAT} (got ${data && data.format})`);
  }
  return data;
}

function bytesOf(b64) {
  const bin = atob(b64 || "");
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

/** Little-endian float32 array from base64. */
export function float32Of(b64) {
  const bytes = bytesOf(b64);
  if (bytes.length % 4) throw new Error("a float32 array's byte count is not a multiple of 4");
  return new Float32Array(bytes.buffer);
}

/** Little-endian unsigned integers (2 or 4 bytes each) from base64. */
export function uintOf(b64, bytesEach) {
  const bytes = bytesOf(b64);
  if (bytes.length % bytesEach) throw new Error(`an array's byte count is not a multiple of ${bytesEach}`);
  return bytesEach === 2 ? new Uint16Array(bytes.buffer) : new Uint32Array(bytes.buffer);
}

/** World-frame vertices (Float32Array, 3V) and faces (3T) of an embedded mesh. */
function meshOf(m) {
  const levels = uintOf(m.vertices, 2);
  const vertices = new Float32Array(levels.length);
  for (let i = 0; i < levels.length; i++) vertices[i] = m.origin[i % 3] + levels[i] * m.step[i % 3];
  const faces = uintOf(m.faces, m.index_bytes);
  return { detection: m.detection, vertices, faces: Uint32Array.from(faces) };
}

function vec(v, n, what) {
  if (!Array.isArray(v) || v.length !== n || !v.every(Number.isFinite)) {
    throw new Error(`${what}: expected ${n} finite numbers`);
  }
  return v.map(Number);
}

/** Detections of either source, with their class id from the class list. */
export function detectionsOf(list, classes) {
  return (list || []).map((d, index) => {
    const where = `detection ${index}`;
    const classId = Number.isInteger(d.class_id) ? d.class_id : classes.indexOf(d.label);
    if (classId < 0 || classId >= classes.length) {
      throw new Error(`${where}: label ${JSON.stringify(d.label)} is not a class`);
    }
    if (!Array.isArray(d.corners) || d.corners.length !== 8) {
      throw new Error(`${where}: expected 8 corners`);
    }
    return {
      index,
      label: classes[classId],
      classId,
      score: Number(d.score),
      center: vec(d.center, 3, `${where}.center`),
      size: vec(d.size, 3, `${where}.size`),
      yaw: Number(d.yaw),
      corners: d.corners.map((c, k) => vec(c, 3, `${where}.corners[${k}]`)),
    };
  });
}

/** Top-left 3x3 of a 3x3 or 4x4 matrix given as nested lists. */
export function intrinsics3(K) {
  if (!Array.isArray(K) || (K.length !== 3 && K.length !== 4)) {
    throw new Error("K: expected a 3x3 or 4x4 matrix");
  }
  return K.slice(0, 3).map((row, i) => vec(row.slice(0, 3), 3, `K row ${i}`));
}

/** The result embedded by sdk/viewer.py. */
export function resultOfEmbedded(data) {
  const r = data.result;
  const points = float32Of(r.points);
  const scores = float32Of(r.surface_scores);
  if (points.length !== 3 * scores.length) {
    throw new Error(`${points.length / 3} points but ${scores.length} surface scores`);
  }
  return {
    detections: detectionsOf(r.detections, data.classes),
    points,
    scores,
    frames: (r.frames || []).map((f) => ({
      id: f.id, K: intrinsics3(f.K), pose: f.pose, width: f.width, height: f.height, src: f.image,
    })),
    meshes: (r.meshes || []).map(meshOf),
    title: data.title || "",
    warnings: r.warnings || [],
    boxSource: r.box_source || "",
  };
}

/**
 * The result of a POST /detect answer (JSON, with return_points) for uploaded frames:
 * uploads = [{name, src, width, height}] in the order sent, cameras = the parsed cameras.json.
 */
export function resultOfResponse(answer, classes, uploads, cameras) {
  const points = Float32Array.from((answer.points || []).flat());
  const scores = Float32Array.from(answer.surface_scores || []);
  if (points.length !== 3 * scores.length) {
    throw new Error(`the answer has ${points.length / 3} points but ${scores.length} scores`);
  }
  const frames = (answer.keyframes || []).map((i) => {
    const up = uploads[i];
    const cam = cameras[i];
    if (!up || !cam) throw new Error(`keyframe ${i} is not one of the ${uploads.length} frames sent`);
    return { id: i, K: intrinsics3(cam.K), pose: cam.pose, width: up.width, height: up.height,
             src: up.src, name: up.name };
  });
  const model = answer.model || {};
  return {
    detections: detectionsOf(answer.detections, classes),
    points,
    scores,
    frames,
    meshes: [],
    title: [model.name, model.version].filter(Boolean).join(" "),
    warnings: answer.warnings || [],
    boxSource: answer.box_source || "",
  };
}
