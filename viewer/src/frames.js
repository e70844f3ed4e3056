// The keyframe strip: each keyframe with the shown detections' boxes projected on it; a
// click near a projected edge picks that detection.

import { projectSegment, segmentDistance, worldToCamera } from "./project.js";

const PICK_RADIUS = 6; // canvas pixels
const THUMB_HEIGHT = 248; // canvas pixels (drawn at half that on screen: sharp lines)

function cssColor(rgb, alpha = 1) {
  return `rgba(${rgb[0]}, ${rgb[1]}, ${rgb[2]}, ${alpha})`;
}

function loadImage(src) {
  return new Promise((resolve) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => resolve(null); // the frame is drawn without its picture
    img.src = src;
  });
}

export class FrameStrip {
  constructor(container, constants) {
    this.container = container;
    this.constants = constants;
    this.tiles = [];
    this.onPick = () => {};
  }

  async setResult(result) {
    this.container.replaceChildren();
    this.result = result;
    this.tiles = result.frames.map((frame) => this.addTile(frame));
    await Promise.all(this.tiles.map(async (t) => {
      t.image = await loadImage(t.frame.src);
      if (this.state) this.drawTile(t, this.state);
    }));
  }

  addTile(frame) {
    const figure = document.createElement("figure");
    const canvas = document.createElement("canvas");
    const scale = THUMB_HEIGHT / Math.max(1, frame.height);
    canvas.height = THUMB_HEIGHT;
    canvas.width = Math.max(1, Math.round(frame.width * scale));
    canvas.style.width = `${canvas.width / 2}px`;
    canvas.dataset.frame = String(frame.id);
    const caption = document.createElement("figcaption");
    caption.textContent = `frame ${frame.id}`;
    figure.append(canvas, caption);
    this.container.appendChild(figure);
    const tile = { frame, canvas, scale, w2c: worldToCamera(frame.pose), segments: [], image: null };
    canvas.addEventListener("click", (e) => this.pick(tile, e));
    return tile;
  }

  pick(tile, e) {
    const rect = tile.canvas.getBoundingClientRect();
    const x = ((e.clientX - rect.left) / rect.width) * tile.canvas.width;
    const y = ((e.clientY - rect.top) / rect.height) * tile.canvas.height;
    let best = null;
    let bestDistance = PICK_RADIUS;
    for (const s of tile.segments) {
      const d = segmentDistance(x, y, s.a, s.b);
      if (d < bestDistance) [best, bestDistance] = [s.detection, d];
    }
    this.onPick(best);
  }

  update(state) {
    this.state = state;
    for (const t of this.tiles) this.drawTile(t, state);
  }

  drawTile(tile, state) {
    const { canvas, frame, scale } = tile;
    const ctx = canvas.getContext("2d");
    ctx.fillStyle = "#222";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (tile.image) ctx.drawImage(tile.image, 0, 0, canvas.width, canvas.height);
    tile.segments = [];
    const K = frame.K.map((row, i) => (i < 2 ? row.map((v) => v * scale) : row));
    const edges = this.constants.box_edges;
    const shown = this.result.detections.filter((d) => state.shows(d));
    // the selected box last, on top
    shown.sort((a, b) => (a.index === state.selected) - (b.index === state.selected));
    let boxes = 0;
    for (const det of shown) {
      const selected = det.index === state.selected;
      const dim = state.selected !== null && !selected;
      const color = this.constants.class_colors[det.classId];
      ctx.strokeStyle = cssColor(color, dim ? 0.35 : 1);
      ctx.lineWidth = selected ? 5 : 2;
      let seen = false;
      let anchor = null;
      ctx.beginPath();
      for (const [i, j] of edges) {
        const seg = projectSegment(K, tile.w2c, det.corners[i], det.corners[j]);
        if (!seg) continue;
        seen = true;
        ctx.moveTo(...seg[0]);
        ctx.lineTo(...seg[1]);
        tile.segments.push({ detection: det.index, a: seg[0], b: seg[1] });
        for (const p of seg) if (!anchor || p[1] < anchor[1]) anchor = p;
      }
      ctx.stroke();
      if (!seen) continue;
      boxes += 1;
      if (anchor && anchor[0] > -50 && anchor[0] < canvas.width + 50) {
        const text = `${det.label} ${det.score.toFixed(2)}`;
        ctx.font = "bold 18px system-ui, sans-serif";
        const w = ctx.measureText(text).width + 8;
        const x = Math.max(0, Math.min(canvas.width - w, anchor[0] - w / 2));
        const y = Math.max(0, Math.min(canvas.height - 22, anchor[1] - 24));
        ctx.fillStyle = cssColor(color, dim ? 0.35 : 0.9);
        ctx.fillRect(x, y, w, 22);
        ctx.fillStyle = "#fff";
        ctx.fillText(text, x + 4, y + 17);
      }
    }
    canvas.dataset.boxes = String(boxes);
  }
}
