// A motion as one self-contained HTML page: the skeleton drawn in 3D on a 2D canvas, for looking at a clip in
// any browser without installing anything.
//
// The page needs no network (no CDN, no fonts, no images): the joint positions are inlined as a JSON array,
// and the drawing code is a few hundred lines of plain JavaScript. A 2D canvas with our own perspective
// projection is enough for a stick figure and works where WebGL does not (headless browsers without a GPU,
// which is how the viewer is tested).
//
// What the page shows: the caption, the skeleton (bones coloured by side: left blue, right red, centre grey;
// a circle for the head above every joint named "head": several figures side by side get one each) with its
// shadow on a ground grid, play/pause, a frame slider and the frame/time readout. Playback runs at `fps` and loops; it is driven by timers against the
// clock, not requestAnimationFrame, so it also runs in a headless browser under a virtual-time budget. The
// camera orbits its target by mouse drag (or touch), zooms with the wheel, and by default follows the root
// in the ground plane (a checkbox turns that off); double click resets it. Keys: space plays/pauses,
// left/right step one frame.
//
// The ground is the plane y = (lowest joint of the whole clip): the figure stands on it whatever the floor
// convention of the source (HumanML3D joints already have it at 0; BVH imports keep the mocap's own floor).
//
// URL query parameters, for scripted screenshots and tests:
//   frame=N      start paused at frame N (0-based, clamped to the clip)
//   skeleton=0   do not draw the skeleton or its shadow (grid and controls only)
//   yaw=D, pitch=D, distance=M   initial camera orbit (degrees, degrees, metres)
//   follow=0     do not follow the root
//   drag=DX,DY   after loading, send the canvas the pointer events of a mouse drag by (DX, DY) pixels
// The page publishes its state on <body>: data-frame (the frame drawn), data-playing, and data-camera (JSON:
// eye, target, up, fov_y in degrees, yaw/pitch in radians, distance, floor_y, the canvas rectangle and the
// viewport in CSS pixels), so a test can project the joints itself and compare with the pixels.
//
// Projection: a pinhole camera at `eye` looking at `target` with Y up, vertical field of view fov_y over the
// canvas height; a point with camera coordinates (x right, y up, z forward) lands at
// (W/2 + f x/z, H/2 - f y/z), f = (H/2) / tan(fov_y/2). Segments are clipped at z = 0.05 m.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <charconv>
#include <cmath>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::viz {

struct HtmlViewerOptions {
  std::string caption;                 // shown above the figure (HTML-escaped)
  std::string title = "FlowCoMotion";  // the page title (HTML-escaped)
  double fps = 20.0;                   // playback rate; HumanML3D-style joints are 20 fps
};

namespace detail {

inline std::string html_escape(std::string_view s) {
  std::string out;
  out.reserve(s.size());
  for (char c : s) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      case '\'': out += "&#39;"; break;
      default: out += c;
    }
  }
  return out;
}

// A JSON string literal that is also safe inside <script>: '<' is written as \u003c, so "</script>" or
// "<!--" in a name cannot end or change the script element.
inline std::string json_string(std::string_view s) {
  static const char* hex = "0123456789abcdef";
  std::string out = "\"";
  for (char ch : s) {
    const auto c = static_cast<unsigned char>(ch);
    if (c == '"' || c == '\\') {
      out += '\\';
      out += ch;
    } else if (c < 0x20 || c == '<' || c == '>' || c == '&') {
      out += "\\u00";
      out += hex[c >> 4];
      out += hex[c & 15];
    } else {
      out += ch;
    }
  }
  return out + "\"";
}

// Fixed 4 decimals (0.1 mm for metres): enough for a viewer, and a 125-frame clip stays ~60 kB.
inline void append_number(std::string& out, double v) {
  char buf[64];
  const auto r = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::fixed, 4);
  std::string_view s(buf, static_cast<size_t>(r.ptr - buf));
  if (s == "-0.0000") s = "0.0000";
  // Trailing zeros carry nothing: "1.2500" -> "1.25", "2.0000" -> "2".
  while (s.size() > 1 && s.back() == '0' && s.find('.') != std::string_view::npos) s.remove_suffix(1);
  if (!s.empty() && s.back() == '.') s.remove_suffix(1);
  out += s;
}

// Which side of the body a joint is on, from its name: -1 right, +1 left, 0 centre (or unnamed).
inline int side_of(std::string_view name) {
  if (const size_t colon = name.rfind(':'); colon != std::string_view::npos) name.remove_prefix(colon + 1);  // "mixamorig:"
  auto starts = [&](std::string_view p) { return name.substr(0, p.size()) == p; };
  auto ends = [&](std::string_view p) { return name.size() >= p.size() && name.substr(name.size() - p.size()) == p; };
  if (starts("left") || starts("Left") || ends("_L") || ends("_l") || ends(".L")) return 1;
  if (starts("right") || starts("Right") || ends("_R") || ends("_r") || ends(".R")) return -1;
  return 0;
}

// The joints named "head" (any case, after a namespace such as "mixamorig:"): one per figure drawn.
inline std::vector<int> heads_of(const std::vector<std::string>& names) {
  std::vector<int> out;
  for (size_t j = 0; j < names.size(); ++j) {
    std::string n = names[j].substr(names[j].rfind(':') == std::string::npos ? 0 : names[j].rfind(':') + 1);
    for (char& c : n) c = static_cast<char>(c >= 'A' && c <= 'Z' ? c - 'A' + 'a' : c);
    if (n == "head") out.push_back(static_cast<int>(j));
  }
  return out;
}

inline constexpr std::string_view kViewerStyle = R"CSS(
html, body { margin: 0; height: 100%; overflow: hidden; background: #f3f4f6; color: #1f2937;
  font: 14px/1.3 "DejaVu Sans", "Helvetica Neue", Arial, sans-serif; }
body { display: flex; flex-direction: column; }
#caption { padding: 8px 14px; font-size: 16px; font-weight: 600; background: #ffffff; border-bottom: 1px solid #d1d5db;
  white-space: nowrap; overflow: hidden; text-overflow: ellipsis; min-height: 20px; }
#view { flex: 1 1 auto; position: relative; min-height: 0; }
#canvas { position: absolute; left: 0; top: 0; width: 100%; height: 100%; cursor: grab; touch-action: none; }
#canvas.dragging { cursor: grabbing; }
#controls { display: flex; align-items: center; gap: 10px; padding: 6px 12px; background: #ffffff;
  border-top: 1px solid #d1d5db; }
#play { width: 72px; height: 28px; font: inherit; border: 1px solid #9ca3af; border-radius: 4px; background: #f9fafb; cursor: pointer; }
#slider { flex: 1 1 auto; }
#readout { font-variant-numeric: tabular-nums; min-width: 150px; text-align: right; }
#hint { color: #6b7280; font-size: 12px; }
label { user-select: none; }
)CSS";

inline constexpr std::string_view kViewerScript = R"JS(
(function () {
  "use strict";
  const D = FCM_MOTION;
  const T = D.frames, J = D.joints, P = D.positions, parents = D.parents, side = D.side;
  const query = new URLSearchParams(window.location.search);
  const numberParam = (name, fallback) => {
    const v = parseFloat(query.get(name));
    return Number.isFinite(v) ? v : fallback;
  };
  const showSkeleton = query.get("skeleton") !== "0";

  const canvas = document.getElementById("canvas");
  const ctx = canvas.getContext("2d");
  const playButton = document.getElementById("play");
  const slider = document.getElementById("slider");
  const readout = document.getElementById("readout");
  const followBox = document.getElementById("follow");

  const px = (t, j) => P[(t * J + j) * 3], py = (t, j) => P[(t * J + j) * 3 + 1], pz = (t, j) => P[(t * J + j) * 3 + 2];

  // The ground and the body's size, from the whole clip.
  let floorY = Infinity, height = 0;
  for (let t = 0; t < T; ++t) {
    let lo = Infinity, hi = -Infinity;
    for (let j = 0; j < J; ++j) { lo = Math.min(lo, py(t, j)); hi = Math.max(hi, py(t, j)); }
    floorY = Math.min(floorY, lo);
    height = Math.max(height, hi - lo);
  }
  height = Math.max(height, 0.5);
  // Without following, the camera looks at the middle of the clip's ground footprint.
  let cx0 = Infinity, cx1 = -Infinity, cz0 = Infinity, cz1 = -Infinity;
  for (let t = 0; t < T; ++t) {
    cx0 = Math.min(cx0, px(t, 0)); cx1 = Math.max(cx1, px(t, 0));
    cz0 = Math.min(cz0, pz(t, 0)); cz1 = Math.max(cz1, pz(t, 0));
  }

  const deg = Math.PI / 180;
  const defaults = {
    yaw: numberParam("yaw", 35) * deg,
    pitch: numberParam("pitch", 15) * deg,
    distance: numberParam("distance", Math.max(2.5, 2.4 * height)),
  };
  const cam = { yaw: defaults.yaw, pitch: defaults.pitch, distance: defaults.distance, fov: 45 };
  followBox.checked = query.get("follow") !== "0";

  let frame = 0, playing = true;
  if (query.has("frame")) {
    const f = parseInt(query.get("frame"), 10);
    frame = Number.isFinite(f) ? Math.min(Math.max(f, 0), T - 1) : 0;
    playing = false;
  }
  slider.max = String(T - 1);

  function target() {
    if (followBox.checked) return [px(frame, 0), floorY + 0.5 * height, pz(frame, 0)];
    return [(cx0 + cx1) / 2, floorY + 0.5 * height, (cz0 + cz1) / 2];
  }

  // Camera basis for the current orbit: eye on a sphere around the target, Y up.
  function cameraBasis() {
    const tg = target();
    const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
    const eye = [tg[0] + cam.distance * cp * Math.sin(cam.yaw), tg[1] + cam.distance * sp,
                 tg[2] + cam.distance * cp * Math.cos(cam.yaw)];
    const f = norm(sub(tg, eye));
    const r = norm(cross(f, [0, 1, 0]));
    const u = cross(r, f);
    return { eye, tg, f, r, u };
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function norm(a) { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }

  const NEAR = 0.05;
  let W = 0, H = 0, focal = 1, basis = null;
  // World point -> camera coordinates (x right, y up, z forward).
  function toCamera(p) {
    const d = sub(p, basis.eye);
    return [dot(d, basis.r), dot(d, basis.u), dot(d, basis.f)];
  }
  function toScreen(c) { return [W / 2 + focal * c[0] / c[2], H / 2 - focal * c[1] / c[2]]; }
  // A segment in camera coordinates clipped to z >= NEAR, as screen points, or null when wholly behind.
  function clipSegment(a, b) {
    if (a[2] < NEAR && b[2] < NEAR) return null;
    if (a[2] < NEAR || b[2] < NEAR) {
      const s = (NEAR - a[2]) / (b[2] - a[2]);
      const m = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), NEAR];
      if (a[2] < NEAR) a = m; else b = m;
    }
    return [toScreen(a), toScreen(b)];
  }
  function line(a, b, style, width) {
    const s = clipSegment(toCamera(a), toCamera(b));
    if (!s) return;
    ctx.strokeStyle = style; ctx.lineWidth = width;
    ctx.beginPath(); ctx.moveTo(s[0][0], s[0][1]); ctx.lineTo(s[1][0], s[1][1]); ctx.stroke();
  }

  function drawGrid() {
    const step = 0.5, half = 6;
    const tg = basis.tg;
    const gx = Math.round(tg[0] / step) * step, gz = Math.round(tg[2] / step) * step;
    for (let i = -half * 2; i <= half * 2; ++i) {
      const major = Math.abs(Math.round((gx + i * step) / step)) % 2 === 0;
      line([gx + i * step, floorY, gz - half], [gx + i * step, floorY, gz + half], major ? "#b6bcc6" : "#d5d9df", 1);
      const majorZ = Math.abs(Math.round((gz + i * step) / step)) % 2 === 0;
      line([gx - half, floorY, gz + i * step], [gx + half, floorY, gz + i * step], majorZ ? "#b6bcc6" : "#d5d9df", 1);
    }
  }

  const boneColour = [ "#dc2626", "#4b5563", "#2563eb" ];  // right, centre, left
  function drawSkeleton(t) {
    // Shadow: the bones flattened onto the ground.
    ctx.lineCap = "round";
    for (let j = 0; j < J; ++j) {
      const p = parents[j];
      if (p < 0) continue;
      line([px(t, p), floorY, pz(t, p)], [px(t, j), floorY, pz(t, j)], "rgba(55,65,81,0.18)", 5);
    }
    // Bones far to near, so nearer limbs cover farther ones.
    const bones = [];
    for (let j = 0; j < J; ++j) {
      const p = parents[j];
      if (p < 0) continue;
      const a = toCamera([px(t, p), py(t, p), pz(t, p)]), b = toCamera([px(t, j), py(t, j), pz(t, j)]);
      bones.push({ a, b, j, depth: (a[2] + b[2]) / 2 });
    }
    bones.sort((x, y) => y.depth - x.depth);
    for (const bone of bones) {
      const s = clipSegment(bone.a, bone.b);
      if (!s) continue;
      const width = Math.max(2, Math.min(9, 0.045 * focal / Math.max(bone.depth, NEAR)));
      ctx.strokeStyle = boneColour[side[bone.j] + 1]; ctx.lineWidth = width;
      ctx.beginPath(); ctx.moveTo(s[0][0], s[0][1]); ctx.lineTo(s[1][0], s[1][1]); ctx.stroke();
    }
    for (let j = 0; j < J; ++j) {
      const c = toCamera([px(t, j), py(t, j), pz(t, j)]);
      if (c[2] < NEAR) continue;
      const s = toScreen(c);
      const r = Math.max(2, Math.min(8, 0.03 * focal / c[2]));
      ctx.fillStyle = "#111827";
      ctx.beginPath(); ctx.arc(s[0], s[1], r, 0, 2 * Math.PI); ctx.fill();
    }
    // A joint named "head" is at the skull base (SMPL, Bandai): a circle just above it reads as a head.
    for (const h of D.heads) {
      const c = toCamera([px(t, h), py(t, h) + 0.09, pz(t, h)]);
      if (c[2] >= NEAR) {
        const s = toScreen(c);
        ctx.fillStyle = "#e5e7eb"; ctx.strokeStyle = "#4b5563"; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.arc(s[0], s[1], focal * 0.1 / c[2], 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      }
    }
  }

  function resize() {
    const rect = canvas.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    W = rect.width; H = rect.height;
    canvas.width = Math.max(1, Math.round(W * dpr)); canvas.height = Math.max(1, Math.round(H * dpr));
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }

  function draw() {
    if (canvas.width !== Math.round(canvas.getBoundingClientRect().width * (window.devicePixelRatio || 1))) resize();
    basis = cameraBasis();
    focal = (H / 2) / Math.tan(cam.fov * deg / 2);
    ctx.fillStyle = "#f3f4f6";
    ctx.fillRect(0, 0, W, H);
    drawGrid();
    if (showSkeleton) drawSkeleton(frame);
    slider.value = String(frame);
    readout.textContent = "frame " + (frame + 1) + " / " + T + "  \u00b7  " + (frame / D.fps).toFixed(2) + " s";
    playButton.textContent = playing ? "\u275a\u275a Pause" : "\u25b6 Play";
    const rect = canvas.getBoundingClientRect();
    document.body.dataset.frame = String(frame);
    document.body.dataset.playing = String(playing);
    document.body.dataset.camera = JSON.stringify({ eye: basis.eye, target: basis.tg, up: [0, 1, 0], fov_y: cam.fov,
      yaw: cam.yaw, pitch: cam.pitch, distance: cam.distance, floor_y: floorY,
      canvas: { left: rect.left, top: rect.top, width: W, height: H },
      viewport: { width: window.innerWidth, height: window.innerHeight } });
  }

  // Playback: the frame is a function of the time since the last anchor, so it keeps fps whatever the
  // timer jitter. Timers rather than requestAnimationFrame: they also run where no frames are being
  // composited (headless browsers under a virtual-time budget, which is how playback is tested).
  let timer = null, anchorTime = 0, anchorFrame = frame;
  function tick() {
    timer = null;
    if (!playing) return;
    const elapsed = (performance.now() - anchorTime) * D.fps / 1000;
    const f = (anchorFrame + Math.floor(elapsed)) % T;
    if (f !== frame) { frame = f; draw(); }
    timer = window.setTimeout(tick, Math.max(1, (Math.floor(elapsed) + 1 - elapsed) * 1000 / D.fps));
  }
  function restart() {
    if (timer !== null) { window.clearTimeout(timer); timer = null; }
    anchorTime = performance.now(); anchorFrame = frame;
    draw();
    if (playing) tick();
  }
  function setPlaying(p) { playing = p; restart(); }
  function setFrame(f) { frame = ((f % T) + T) % T; restart(); }

  playButton.addEventListener("click", () => setPlaying(!playing));
  slider.addEventListener("input", () => { playing = false; setFrame(parseInt(slider.value, 10)); });
  followBox.addEventListener("change", draw);
  window.addEventListener("keydown", (e) => {
    // Focused controls handle their own keys (space clicks a button, arrows move the slider).
    if (e.target instanceof HTMLButtonElement || e.target instanceof HTMLInputElement) return;
    if (e.key === " ") { e.preventDefault(); setPlaying(!playing); }
    else if (e.key === "ArrowLeft") { playing = false; setFrame(frame - 1); }
    else if (e.key === "ArrowRight") { playing = false; setFrame(frame + 1); }
  });
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY }; canvas.classList.add("dragging");
    try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic events have no capturable pointer */ }
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    cam.yaw -= (e.clientX - drag.x) * 0.008;
    cam.pitch = Math.min(1.45, Math.max(-0.2, cam.pitch + (e.clientY - drag.y) * 0.008));
    drag = { x: e.clientX, y: e.clientY };
    draw();
  });
  const endDrag = () => { drag = null; canvas.classList.remove("dragging"); };
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    cam.distance = Math.min(50, Math.max(0.5, cam.distance * Math.exp(e.deltaY * 0.001)));
    draw();
  }, { passive: false });
  canvas.addEventListener("dblclick", () => { Object.assign(cam, defaults); draw(); });
  window.addEventListener("resize", () => { resize(); draw(); });

  // drag=DX,DY: the same pointer events a mouse drag by (DX, DY) pixels sends, for scripted views.
  function simulateDrag(spec) {
    const d = spec.split(",").map(parseFloat);
    if (d.length !== 2 || !d.every(Number.isFinite)) return;
    const r = canvas.getBoundingClientRect(), x = r.left + r.width / 2, y = r.top + r.height / 2;
    const ev = (type, cx, cy) => canvas.dispatchEvent(new PointerEvent(type, { clientX: cx, clientY: cy, pointerId: 1, bubbles: true }));
    ev("pointerdown", x, y); ev("pointermove", x + d[0], y + d[1]); ev("pointerup", x + d[0], y + d[1]);
  }

  resize();
  if (query.has("drag")) simulateDrag(query.get("drag"));
  restart();
})();
)JS";

}  // namespace detail

// joints: [T, 3*J] rows of (x0, y0, z0, x1, ...) in metres, Y up (any Eigen matrix expression; row-major
// order of values is what counts, the storage order of `joints` does not matter). parents: J entries, -1 for
// a root, otherwise the index of another joint. names: empty or J names; a name starting with "left"/"right"
// (or ending in _L/_R) colours that joint's bone by side.
// Throws fcm::ShapeError for empty or mis-shaped input, a non-finite position or bad parents,
// fcm::ConfigError for a bad fps.
template <class Derived>
std::string render_html_viewer(const Eigen::MatrixBase<Derived>& joints, const std::vector<int>& parents,
                               const HtmlViewerOptions& options = {}, const std::vector<std::string>& names = {}) {
  const Index frames = joints.rows(), J = static_cast<Index>(parents.size());
  if (J == 0) throw ShapeError("render_html_viewer: parents is empty (expected one entry per joint)");
  if (frames < 1) throw ShapeError("render_html_viewer: joints has no frames (expected shape [T >= 1, 3*J])");
  if (joints.cols() != 3 * J)
    throw ShapeError("render_html_viewer: joints: expected shape " + shape_string(-1, 3 * J) + " for " +
                     std::to_string(J) + " joints (-1 = any), got " + shape_of(joints));
  if (!names.empty() && static_cast<Index>(names.size()) != J)
    throw ShapeError("render_html_viewer: names has " + std::to_string(names.size()) + " entries, expected " +
                                std::to_string(J) + " (one per joint) or none");
  for (Index j = 0; j < J; ++j) {
    const int p = parents[static_cast<size_t>(j)];
    if (p < -1 || p >= J || p == j)
      throw ShapeError("render_html_viewer: parents[" + std::to_string(j) + "] = " + std::to_string(p) +
                                  " (expected -1 or another joint index below " + std::to_string(J) + ")");
  }
  if (!(options.fps > 0) || !std::isfinite(options.fps))
    throw ConfigError("render_html_viewer: fps must be positive and finite, got " + std::to_string(options.fps));

  std::string data = "{\"frames\":" + std::to_string(frames) + ",\"joints\":" + std::to_string(J) + ",\"fps\":";
  detail::append_number(data, options.fps);
  data += ",\"parents\":[";
  for (Index j = 0; j < J; ++j) data += (j ? "," : "") + std::to_string(parents[static_cast<size_t>(j)]);
  data += "],\"side\":[";
  for (Index j = 0; j < J; ++j)
    data += (j ? "," : "") + std::to_string(names.empty() ? 0 : detail::side_of(names[static_cast<size_t>(j)]));
  data += "],\"heads\":[";
  const std::vector<int> heads = detail::heads_of(names);
  for (size_t k = 0; k < heads.size(); ++k) data += (k ? "," : "") + std::to_string(heads[k]);
  data += "],\"names\":[";
  for (size_t j = 0; j < names.size(); ++j) data += (j ? "," : "") + detail::json_string(names[j]);
  data += "],\"positions\":[";
  data.reserve(data.size() + static_cast<size_t>(frames * J * 3 * 8));
  for (Index t = 0; t < frames; ++t) {
    for (Index c = 0; c < 3 * J; ++c) {
      const double v = static_cast<double>(joints(t, c));
      if (!std::isfinite(v))
        throw ShapeError("render_html_viewer: joints has a non-finite value at frame " + std::to_string(t) +
                                    ", joint " + std::to_string(c / 3) + ", coordinate " + "xyz"[c % 3]);
      if (t || c) data += ',';
      detail::append_number(data, v);
    }
  }
  data += "]}";

  std::string html;
  html.reserve(data.size() + detail::kViewerScript.size() + 4096);
  html += "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n";
  html += "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n";
  html += "<title>" + detail::html_escape(options.title) + "</title>\n<style>";
  html += detail::kViewerStyle;
  html += "</style>\n</head>\n<body>\n<div id=\"caption\">" + detail::html_escape(options.caption) + "</div>\n";
  html += "<div id=\"view\"><canvas id=\"canvas\"></canvas></div>\n";
  html += "<div id=\"controls\"><button id=\"play\" type=\"button\">Play</button>"
          "<input id=\"slider\" type=\"range\" min=\"0\" max=\"" + std::to_string(frames - 1) +
          "\" step=\"1\" value=\"0\" aria-label=\"frame\">"
          "<span id=\"readout\"></span>"
          "<label><input id=\"follow\" type=\"checkbox\" checked> follow</label>"
          "<span id=\"hint\">drag: orbit &middot; wheel: zoom &middot; space: play</span></div>\n";
  html += "<script>\nconst FCM_MOTION = " + data + ";\n";
  html += detail::kViewerScript;
  html += "</script>\n</body>\n</html>\n";
  return html;
}

}  // namespace fcm::viz
