// What the user chose, shared by the 3D view, the frame strip and the table: the score
// threshold, the hidden classes, the selected detection and the display toggles. Views
// subscribe and redraw from it; none keeps its own copy of the filter.

export class ViewState {
  constructor(threshold) {
    this.threshold = threshold;
    this.hidden = new Set(); // class ids switched off
    this.selected = null; // detection index or null
    this.plainPoints = false;
    this.showCameras = true;
    this.showMeshes = true;
    this.listeners = [];
  }

  /** Whether a detection passes the threshold and its class is on. */
  shows(det) {
    return det.score >= this.threshold && !this.hidden.has(det.classId);
  }

  subscribe(fn) {
    this.listeners.push(fn);
  }

  set(patch) {
    Object.assign(this, patch);
    this.notify();
  }

  toggleClass(classId, on) {
    if (on) this.hidden.delete(classId);
    else this.hidden.add(classId);
    this.notify();
  }

  select(index) {
    this.selected = index === this.selected ? null : index;
    this.notify();
  }

  notify() {
    for (const fn of this.listeners) fn(this);
  }
}
