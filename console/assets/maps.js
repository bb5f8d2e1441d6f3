// DreamFly console: top-down maps. One drawing for the fleet map, the UAV page and a replayed
// flight: UAV markers (heading, status colour, name), trails, start and goal markers, over
// the city's map image when the console has one for that world (GET /api/maps/<world>.json
// and .png), else over a grid in metres. Loaded before app.js; uses its helpers at call time.
'use strict';

const MAP_MARGIN_PX = 18;
const MAP_MIN_SPAN = 20;        // metres: a hovering UAV is not drawn at infinite zoom
const mapBounds = new Map();    // world → bounds object, or null once known to be absent
const mapLoading = new Set();

// The bounds of a world's map image, once fetched; undefined while unknown (it is being
// fetched, and `onLoaded` is called when it arrives), null when the console has none.
function worldBounds(world, onLoaded) {
  if (!world) return null;
  if (mapBounds.has(world)) return mapBounds.get(world);
  if (!mapLoading.has(world)) {
    mapLoading.add(world);
    fetch(`/api/maps/${encodeURIComponent(world)}.json`)
      .then((r) => (r.ok ? r.json() : null))
      .catch(() => null)
      .then((b) => {
        const valid = b && ['x_min', 'x_max', 'y_min', 'y_max'].every((k) => Number.isFinite(b[k]))
          && b.x_max > b.x_min && b.y_max > b.y_min;
        mapBounds.set(world, valid ? b : null);
        mapLoading.delete(world);
        onLoaded();
      });
  }
  return undefined;
}

// A projection world (x east, y north, metres) → SVG pixels, one scale for both axes.
function projection(box, w, h) {
  const spanX = Math.max(box.x_max - box.x_min, MAP_MIN_SPAN);
  const spanY = Math.max(box.y_max - box.y_min, MAP_MIN_SPAN);
  const pxPerM = Math.min((w - 2 * MAP_MARGIN_PX) / spanX, (h - 2 * MAP_MARGIN_PX) / spanY);
  const cx = (box.x_min + box.x_max) / 2, cy = (box.y_min + box.y_max) / 2;
  return {
    pxPerM,
    at: ([x, y]) => [w / 2 + (x - cx) * pxPerM, h / 2 - (y - cy) * pxPerM],
    back: ([px, py]) => [cx + (px - w / 2) / pxPerM, cy - (py - h / 2) / pxPerM],
  };
}

function boxAround(points) {
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  return { x_min: Math.min(...xs), x_max: Math.max(...xs), y_min: Math.min(...ys), y_max: Math.max(...ys) };
}

function niceStep(metres) {
  const pow = 10 ** Math.floor(Math.log10(metres));
  return [1, 2, 5, 10].map((m) => m * pow).find((m) => m >= metres) || 10 * pow;
}

// Grid lines every round number of metres, labelled with their coordinate.
function gridNodes(proj, w, h) {
  const nodes = [];
  const step = niceStep(90 / proj.pxPerM);
  const [x0, y1] = proj.back([0, 0]), [x1, y0] = proj.back([w, h]);
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    const [px] = proj.at([x, 0]);
    nodes.push(svgEl('line', { x1: px, x2: px, y1: 0, y2: h, class: 'grid-line' }),
      svgEl('text', { x: px + 3, y: h - 4, class: 'grid-label' }, `${x} m`));
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    const [, py] = proj.at([0, y]);
    nodes.push(svgEl('line', { x1: 0, x2: w, y1: py, y2: py, class: 'grid-line' }),
      svgEl('text', { x: 3, y: py - 3, class: 'grid-label' }, `${y} m`));
  }
  return nodes;
}

function mapScaleBar(proj, h) {
  const metres = niceStep(60 / proj.pxPerM);
  const len = metres * proj.pxPerM;
  const x0 = 12, y0 = h - 16;
  return [
    svgEl('path', { d: `M${x0},${y0 - 5} V${y0} H${(x0 + len).toFixed(1)} V${y0 - 5}`, class: 'scale-bar' }),
    svgEl('text', { x: x0 + len / 2, y: y0 - 6, class: 'axis-label', 'text-anchor': 'middle' }, `${metres} m`),
  ];
}

// Draws `uavs` ({ uav, pose, trail: [[x, y]...], start, goal, status }) on `svg` (its viewBox
// gives the size). `world` picks the background; `onClick(uav)` makes markers links.
function drawMap(svg, { world, uavs, onClick, redraw }) {
  const [, , w, h] = svg.getAttribute('viewBox').split(' ').map(Number);
  const bounds = worldBounds(world, redraw);
  const points = [];
  for (const u of uavs) {
    points.push(...u.trail);
    if (u.pose) points.push([u.pose.x, u.pose.y]);
    if (u.start) points.push(u.start);
    if (u.goal) points.push(u.goal);
  }
  const nodes = [svgEl('rect', { x: 0, y: 0, width: w, height: h, class: 'plot-bg' })];
  if (!bounds && !points.length) {
    nodes.push(svgEl('text', { x: w / 2, y: h / 2, class: 'axis-label', 'text-anchor': 'middle' }, 'no position yet'));
    svg.replaceChildren(...nodes);
    return;
  }
  const proj = projection(bounds || boxAround(points), w, h);
  if (bounds) {
    const [ix, iy] = proj.at([bounds.x_min, bounds.y_max]);
    const [jx, jy] = proj.at([bounds.x_max, bounds.y_min]);
    nodes.push(svgEl('image', {
      href: `/api/maps/${encodeURIComponent(world)}.png`, x: ix, y: iy, width: jx - ix, height: jy - iy,
      preserveAspectRatio: 'none', class: 'map-image',
    }));
  } else {
    nodes.push(...gridNodes(proj, w, h));
  }
  const fix = (p) => proj.at(p).map((v) => v.toFixed(1));
  for (const u of uavs) {
    if (u.trail.length > 1) {
      nodes.push(svgEl('polyline', { class: 'flown-path', points: u.trail.map((p) => fix(p).join(',')).join(' ') }));
    }
  }
  for (const u of uavs) {
    if (u.start) nodes.push(pointMarker('start', fix(u.start), `${u.uav}: start`));
    if (u.goal) nodes.push(pointMarker('goal', fix(u.goal), `${u.uav}: goal`));
  }
  nodes.push(...mapScaleBar(proj, h));
  // Markers are kept and moved, not redrawn: a click must not land on a node replaced
  // between the press and the release (the fleet map redraws twice a second).
  const layer = svg.querySelector('g.uav-markers') || svgEl('g', { class: 'uav-markers' });
  svg.replaceChildren(...nodes, layer);
  const seen = new Set();
  for (const u of uavs) {
    if (!u.pose) continue;
    seen.add(u.uav);
    let marker = [...layer.children].find((m) => m.dataset.uav === u.uav);
    if (!marker) {
      marker = newUavMarker(u.uav, onClick);
      layer.append(marker);
    }
    placeUavMarker(marker, u, fix([u.pose.x, u.pose.y]));
  }
  for (const m of [...layer.children]) if (!seen.has(m.dataset.uav)) m.remove();
}

function pointMarker(kind, [x, y], title) {
  const g = svgEl('g', { class: `marker-${kind}`, transform: `translate(${x},${y})` });
  if (kind === 'goal') g.append(svgEl('circle', { r: 7 }), svgEl('circle', { r: 2.5 }));
  else g.append(svgEl('rect', { x: -4, y: -4, width: 8, height: 8 }));
  g.append(svgEl('title', {}, title));
  return g;
}

function newUavMarker(uav, onClick) {
  const g = svgEl('g', { 'data-uav': uav });
  // A round target bigger than the arrow, so a click need not hit the arrow exactly.
  g.append(svgEl('circle', { r: 13, class: 'uav-hit' }), svgEl('polygon', { points: '11,0 -7,6 -7,-6' }),
    svgEl('text', { x: 10, y: -9, class: 'uav-label' }, uav), svgEl('title'));
  if (onClick) g.addEventListener('click', () => onClick(uav));
  g.dataset.clickable = onClick ? 'yes' : '';
  return g;
}

function placeUavMarker(g, u, [x, y]) {
  // Yaw is counter-clockwise from east; with y flipped, SVG's clockwise rotate needs -yaw.
  const deg = (-(u.pose.yaw || 0) * 180) / Math.PI;
  g.setAttribute('class', `uav-marker status-${u.status || 'UNKNOWN'}${g.dataset.clickable ? ' clickable' : ''}`);
  g.setAttribute('transform', `translate(${x},${y})`);
  g.querySelector('polygon').setAttribute('transform', `rotate(${deg.toFixed(1)})`);
  g.querySelector('title').textContent =
    `${u.uav}: ${u.status || ''} at (${fmt(u.pose.x)}, ${fmt(u.pose.y)}, ${fmt(u.pose.z)}) m`;
}
