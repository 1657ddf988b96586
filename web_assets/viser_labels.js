// Loaded into viser's page by the console's proxy (server.web.viser_proxy): names each
// panel slider's thumb after the slider's label. viser labels the slider's root (a
// <label for=...>) but leaves the thumb, which takes the focus and the arrow keys,
// with an empty aria-label, so that a screen reader says only "slider".
(function () {
  "use strict";
  function nameThumbs(root) {
    root.querySelectorAll('[role="slider"]').forEach(function (thumb) {
      const owner = thumb.closest("[id]");
      if (!owner) return;
      const label = document.querySelector('label[for="' + CSS.escape(owner.id) + '"]');
      const text = label ? label.textContent.trim() : "";
      if (text && thumb.getAttribute("aria-label") !== text) {
        thumb.setAttribute("aria-label", text);
      }
    });
  }
  function start() {
    nameThumbs(document);
    new MutationObserver(function () { nameThumbs(document); }).observe(
      document.body, { childList: true, subtree: true, attributes: true,
                       attributeFilter: ["aria-label"] });
  }
  if (document.body) start();
  else document.addEventListener("DOMContentLoaded", start);
})();
