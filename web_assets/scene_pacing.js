// Loaded first into viser's page by the console's proxy (server.web.viser_proxy): paces
// the 3D scene's frames so that a software-rendered scene cannot starve the page.
// In "light" mode the frame's animation frames run LIGHT_FPS times a second (the
// scene's render loop and viser's applying of the scene's messages with them; the
// panel's few animations too, except during a drag); in "off" mode (traces only) the
// scene's box is hidden, which viser takes as out of view: its loop goes on applying
// messages and draws nothing. The console page picks the mode (rcmScenePacing.set);
// the choice is kept per browser (localStorage).
(function () {
  "use strict";
  const MODES = ["live", "light", "off"];
  const LIGHT_FPS = 2;
  const STORAGE_KEY = "rcm.scene3d";
  const SOFTWARE_RENDERERS = /swiftshader|llvmpipe|softpipe|software/i;
  const nativeFrame = window.requestAnimationFrame.bind(window);
  const nativeCancel = window.cancelAnimationFrame.bind(window);
  const pending = new Map(); // our frame request id -> the native one it waits on
  let nextId = 1;
  let frameOpenedMs = -Infinity; // the frame time at which callbacks last ran (light)
  let pointerDown = false; // a drag in the panel or the scene runs at the native rate
  let drew = false;
  let drawingFrames = 0; // frames that drew, since the page loaded
  let sceneCanvas = null; // the canvas the scene draws on

  function softwareRenderer() {
    try {
      const gl = document.createElement("canvas").getContext("webgl");
      if (!gl) return true;
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "";
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();
      return SOFTWARE_RENDERERS.test(String(name));
    } catch (err) {
      return false;
    }
  }

  const software = softwareRenderer();
  function storedMode() {
    try {
      const stored = window.localStorage.getItem(STORAGE_KEY);
      return MODES.includes(stored) ? stored : null;
    } catch (err) {
      return null;
    }
  }
  let mode = storedMode() || (software ? "light" : "live");

  for (const proto of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!proto) continue;
    for (const name of ["drawArrays", "drawElements", "drawArraysInstanced",
      "drawElementsInstanced"]) {
      const draw = proto.prototype[name];
      if (!draw) continue;
      proto.prototype[name] = function (...args) {
        drew = true;
        if (sceneCanvas !== this.canvas) {
          sceneCanvas = this.canvas;
          showCanvas();
        }
        return draw.apply(this, args);
      };
    }
  }

  // In light mode a frame runs its callbacks only LIGHT_FPS times a second (every
  // callback asked for by then runs in that frame, so none starves another); a callback
  // asked for meanwhile waits, native frame by native frame.
  function due(timeMs) {
    if (mode !== "light" || pointerDown || timeMs === frameOpenedMs) return true;
    if (timeMs - frameOpenedMs < 1000 / LIGHT_FPS - 2) return false;
    frameOpenedMs = timeMs;
    return true;
  }

  window.requestAnimationFrame = function (callback) {
    const id = nextId++;
    const tick = (timeMs) => {
      if (!due(timeMs)) {
        pending.set(id, nativeFrame(tick));
        return;
      }
      pending.delete(id);
      drew = false;
      callback(timeMs);
      if (drew) drawingFrames += 1;
    };
    pending.set(id, nativeFrame(tick));
    return id;
  };
  window.cancelAnimationFrame = function (id) {
    const native = pending.get(id);
    if (native !== undefined) nativeCancel(native);
    pending.delete(id);
  };
  window.addEventListener("pointerdown", () => { pointerDown = true; }, true);
  window.addEventListener("pointerup", () => { pointerDown = false; }, true);
  window.addEventListener("pointercancel", () => { pointerDown = false; }, true);

  // viser watches the canvas's third ancestor (its viewer's box, in react-three-fiber's
  // two wrappers) for being in view; hidden, it draws nothing.
  function showCanvas() {
    document.documentElement.classList.toggle("rcm-scene-off", mode === "off");
    const box = sceneCanvas?.parentElement?.parentElement?.parentElement;
    if (box) box.style.display = mode === "off" ? "none" : "";
  }

  function set(next) {
    if (!MODES.includes(next)) throw new Error(`3D view mode must be one of ${MODES}`);
    mode = next;
    try {
      window.localStorage.setItem(STORAGE_KEY, mode);
    } catch (err) { /* private mode: the choice lasts this load only */ }
    showCanvas();
  }

  const style = document.createElement("style");
  style.textContent = "html.rcm-scene-off body::after { content: '3D view off (traces only): the panel " +
    "still works'; position: fixed; left: 16px; top: 16px; z-index: 1; padding: 4px 8px; " +
    "font: 13px system-ui, sans-serif; color: #495057; background: #f1f3f5; " +
    "border-radius: 4px; pointer-events: none; }";
  document.documentElement.appendChild(style);
  showCanvas();

  window.rcmScenePacing = {
    modes: MODES, lightFps: LIGHT_FPS, software,
    get mode() { return mode; },
    get frames() { return drawingFrames; },
    set,
  };
})();
