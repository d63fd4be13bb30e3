// Offscreen camera rendering on the CPU: EGL surfaceless (Mesa llvmpipe) +
// MuJoCo's renderer, JPEG via OpenCV. One GL context, used from one thread.
#pragma once
#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <mujoco/mujoco.h>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

struct Renderer {
  EGLDisplay dpy = EGL_NO_DISPLAY;
  EGLContext ctx = EGL_NO_CONTEXT;
  mjvScene scn;
  mjvCamera cam;
  mjvOption opt;
  mjrContext con;
  int size_px = 0;
  bool ready = false;
  std::vector<unsigned char> rgb, flipped;

  // Must run before any other thread reads the model (it edits m->vis). "" on success.
  std::string init(mjModel* m, int size) {
    size_px = size;
    auto get_display = (PFNEGLGETPLATFORMDISPLAYEXTPROC)eglGetProcAddress("eglGetPlatformDisplayEXT");
    if (!get_display) return "EGL has no eglGetPlatformDisplayEXT";
    dpy = get_display(EGL_PLATFORM_SURFACELESS_MESA, EGL_DEFAULT_DISPLAY, nullptr);
    EGLint major, minor;
    if (dpy == EGL_NO_DISPLAY || !eglInitialize(dpy, &major, &minor)) return "cannot open an EGL surfaceless display";
    EGLConfig cfg;
    EGLint n = 0;
    for (EGLint surface : {EGLint(EGL_PBUFFER_BIT), EGLint(0)}) {  // surfaceless displays have no window configs
      const EGLint attrs[] = {EGL_RED_SIZE, 8, EGL_GREEN_SIZE, 8, EGL_BLUE_SIZE, 8, EGL_DEPTH_SIZE, 24,
                              EGL_SURFACE_TYPE, surface, EGL_RENDERABLE_TYPE, EGL_OPENGL_BIT, EGL_NONE};
      if (eglChooseConfig(dpy, attrs, &cfg, 1, &n) && n > 0) break;
    }
    if (n < 1) return "no suitable EGL config (is Mesa's EGL installed? apt-get install libegl-mesa0)";
    if (!eglBindAPI(EGL_OPENGL_API)) return "cannot bind the OpenGL API";
    ctx = eglCreateContext(dpy, cfg, EGL_NO_CONTEXT, nullptr);
    if (ctx == EGL_NO_CONTEXT) return "cannot create an EGL context";
    if (!eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, ctx)) return "cannot make the EGL context current";
    if (m->vis.global.offwidth < size) m->vis.global.offwidth = size;
    if (m->vis.global.offheight < size) m->vis.global.offheight = size;
    m->vis.quality.offsamples = 0;  // multisampling costs ~2x on llvmpipe
    mjv_defaultScene(&scn);
    mjv_defaultCamera(&cam);
    mjv_defaultOption(&opt);
    mjr_defaultContext(&con);
    mjv_makeScene(m, &scn, 2000);
    mjr_makeContext(m, &con, mjFONTSCALE_100);
    mjr_setBuffer(mjFB_OFFSCREEN, &con);
    if (con.currentBuffer != mjFB_OFFSCREEN) return "offscreen framebuffer not available";
    scn.flags[mjRND_SHADOW] = 0;
    scn.flags[mjRND_REFLECTION] = 0;
    rgb.resize(3 * size * size);
    flipped.resize(3 * size * size);
    ready = true;
    return "";
  }

  // Renders camera `camid` of d; fills `out` with JPEG (quality > 0) or raw RGB bytes, top row first.
  void render(const mjModel* m, mjData* d, int camid, int jpeg_quality, std::vector<unsigned char>& out) {
    cam.type = mjCAMERA_FIXED;
    cam.fixedcamid = camid;
    mjrRect vp = {0, 0, size_px, size_px};
    mjv_updateScene(m, d, &opt, nullptr, &cam, mjCAT_ALL, &scn);
    scn.flags[mjRND_SHADOW] = 0;
    mjr_render(vp, &scn, &con);
    mjr_readPixels(rgb.data(), nullptr, vp, &con);
    const int row = 3 * size_px;
    for (int y = 0; y < size_px; y++) {  // GL rows are bottom-up; OpenCV wants BGR
      const unsigned char* src = rgb.data() + (size_px - 1 - y) * row;
      unsigned char* dst = flipped.data() + y * row;
      for (int x = 0; x < size_px; x++) {
        dst[3 * x + 0] = src[3 * x + (jpeg_quality > 0 ? 2 : 0)];
        dst[3 * x + 1] = src[3 * x + 1];
        dst[3 * x + 2] = src[3 * x + (jpeg_quality > 0 ? 0 : 2)];
      }
    }
    if (jpeg_quality > 0) {
      cv::Mat img(size_px, size_px, CV_8UC3, flipped.data());
      cv::imencode(".jpg", img, out, {cv::IMWRITE_JPEG_QUALITY, jpeg_quality});
    } else {
      out = flipped;
    }
  }

  ~Renderer() {
    if (ready) {
      mjr_freeContext(&con);
      mjv_freeScene(&scn);
    }
    if (ctx != EGL_NO_CONTEXT) eglDestroyContext(dpy, ctx);
    if (dpy != EGL_NO_DISPLAY) eglTerminate(dpy);
  }
};
