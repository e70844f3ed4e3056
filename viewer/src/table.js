// The detections table: class, score, centre, size, yaw; sorts by the clicked column
// (again: the other way), shows only what the filter passes, a click selects.

function fmt(values, digits = 2) {
  return values.map((v) => v.toFixed(digits)).join(", ");
}

function compare(a, b, key) {
  const x = a[key];
  const y = b[key];
  if (Array.isArray(x)) {
    for (let k = 0; k < x.length; k++) if (x[k] !== y[k]) return x[k] - y[k];
    return 0;
  }
  if (typeof x === "string") return x.localeCompare(y);
  return x - y;
}

export class DetectionTable {
  constructor(table, empty, constants) {
    this.table = table;
    this.body = table.tBodies[0];
    this.empty = empty;
    this.constants = constants;
    this.sortKey = "score";
    this.descending = true;
    this.onPick = () => {};
    for (const th of table.tHead.rows[0].cells) {
      th.addEventListener("click", () => this.sortBy(th.dataset.key));
    }
  }

  sortBy(key) {
    if (this.sortKey === key) this.descending = !this.descending;
    else [this.sortKey, this.descending] = [key, key === "score"];
    for (const th of this.table.tHead.rows[0].cells) {
      if (th.dataset.key === key) th.setAttribute("aria-sort", this.descending ? "descending" : "ascending");
      else th.removeAttribute("aria-sort");
    }
    this.render();
  }

  setResult(result) {
    this.result = result;
    this.rows = result.detections.map((det) => this.row(det));
    this.render();
  }

  row(det) {
    const tr = document.createElement("tr");
    tr.dataset.detection = String(det.index);
    tr.dataset.label = det.label;
    const color = this.constants.class_colors[det.classId];
    const cells = [String(det.index), det.label, det.score.toFixed(3), fmt(det.center),
                   fmt(det.size), det.yaw.toFixed(2)];
    cells.forEach((text, k) => {
      const td = document.createElement("td");
      if (k === 1) {
        const sw = document.createElement("span");
        sw.className = "swatch";
        sw.style.background = `rgb(${color.join(", ")})`;
        td.appendChild(sw);
      }
      td.appendChild(document.createTextNode(text));
      tr.appendChild(td);
    });
    tr.addEventListener("click", () => this.onPick(det.index));
    return { det, tr };
  }

  render() {
    if (!this.rows) return;
    const sign = this.descending ? -1 : 1;
    const sorted = [...this.rows].sort((a, b) => sign * compare(a.det, b.det, this.sortKey)
                                               || a.det.index - b.det.index);
    this.body.replaceChildren(...sorted.map((r) => r.tr));
    if (this.state) this.update(this.state);
  }

  update(state) {
    this.state = state;
    let shown = 0;
    for (const { det, tr } of this.rows || []) {
      const on = state.shows(det);
      tr.hidden = !on;
      shown += on ? 1 : 0;
      tr.classList.toggle("selected", state.selected === det.index);
    }
    this.empty.hidden = shown > 0;
    const sel = (this.rows || []).find((r) => r.det.index === state.selected);
    if (sel && !sel.tr.hidden) sel.tr.scrollIntoView({ block: "nearest" });
  }
}
