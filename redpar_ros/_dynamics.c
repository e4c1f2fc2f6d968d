/*
 * redpar_ros._dynamics: the scalar hot path of the robot model, eq. (1), in C.
 *
 * An optional accelerator of RobotModel._fast_terms / _fast_accel /
 * _linearize_terms / _fast_kin and of the plant's RK4 step (redpar_ros/model.py,
 * redpar_ros/plant.py). Every expression is the Python one, operation for
 * operation and in the same order, so that the results are the same floats,
 * bit for bit: C's double arithmetic on x86_64 (SSE2) is IEEE binary64 like
 * Python's float, and setup.py builds this file with -ffp-contract=off (no
 * fused multiply-add) and without -ffast-math. cos, sin, atan2, acos and sqrt
 * are the C library's, which Python's math module calls too.
 * test/test_dynamics_c.py compares the two paths. (For finite inputs: the sign
 * of a NaN, which IEEE leaves open, may differ.)
 *
 * Model(params): params = (l1, l2, I_axis, m_d, I_d, m_E, I_E, g_x, g_y,
 * den_min, m_p, then per leg A_x, A_y, c_x, c_y, mode) -- 31 floats, SI.
 * A geometry outside the workspace (a leg out of reach, or singular) returns
 * None instead of raising, and the Python caller raises its named error.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define NPARAM 31

typedef struct {
    PyObject_HEAD
    double l1, l2, Ia, md, Id, mE, IE, gx, gy, den_min, mp;
    double Ax[4], Ay[4], cx[4], cy[4], mode[4];
} ModelObject;

typedef struct {
    double J[4][3];
    double M[6];      /* m00, m01, m02, m11, m12, m22 */
    double h[3];
    double G[3];
    double legs[4][7];  /* rx, ry, wx, wy, cos q, sin q, den */
} Terms;

/* One leg's geometry at a pose: its platform point r, the distal arm w, cos q and
 * sin q of the drive angle q, and den = l1 w . (-sin q, cos q). */
typedef struct {
    double rx, ry, wx, wy, cq, sq, den, q;
} Leg;

/* Leg i at the pose (x, y, psi), cs = cos psi, sn = sin psi (the leg loop of
 * RobotModel._fast_kin and _fast_terms); -1 where it is out of reach or singular. */
static inline int
leg_at(const ModelObject *m, int i, double x, double y, double cs, double sn, Leg *L)
{
    double l1 = m->l1;
    double l1sq_m_l2sq = l1 * l1 - m->l2 * m->l2;
    double rx = cs * m->cx[i] - sn * m->cy[i];
    double ry = sn * m->cx[i] + cs * m->cy[i];
    double dx = x + rx - m->Ax[i];
    double dy = y + ry - m->Ay[i];
    double D = sqrt(dx * dx + dy * dy);
    double ca = (l1sq_m_l2sq + D * D) / (2.0 * l1 * D);
    if (!(-1.0 < ca && ca < 1.0))
        return -1;
    double q = atan2(dy, dx) + m->mode[i] * acos(ca);
    double cq = cos(q), sq = sin(q);
    double wx = dx - l1 * cq;
    double wy = dy - l1 * sq;
    double den = l1 * (wy * cq - wx * sq);
    if (fabs(den) <= m->den_min)
        return -1;
    L->rx = rx; L->ry = ry; L->wx = wx; L->wy = wy; L->cq = cq; L->sq = sq; L->den = den;
    L->q = q;
    return 0;
}

/* Eq. (1)'s terms at (y, yd); 0 on success, -1 for a geometry outside the workspace.
 * The Python original: RobotModel._fast_terms. */
static int
terms(const ModelObject *m, const double *p, const double *v, Terms *t)
{
    double x = p[0], y = p[1], psi = p[2];
    double xd = v[0], yd = v[1], psid = v[2];
    double cs = cos(psi), sn = sin(psi);
    double l1 = m->l1, l2 = m->l2;
    double Ia = m->Ia, md = m->md, Id = m->Id;
    double gx = m->gx, gy = m->gy;
    int grav = gx != 0.0 || gy != 0.0;
    double half_l1_mp = 0.5 * l1 * m->mp;
    double p2 = psid * psid;
    double m00 = m->mE, m11 = m->mE, m22 = m->IE;
    double m01 = 0.0, m02 = 0.0, m12 = 0.0;
    double h0 = 0.0, h1 = 0.0, h2 = 0.0;
    double G0 = m->mE * gx, G1 = m->mE * gy, G2 = 0.0;
    for (int i = 0; i < 4; i++) {
        Leg L;
        if (leg_at(m, i, x, y, cs, sn, &L) < 0)
            return -1;
        double rx = L.rx, ry = L.ry, wx = L.wx, wy = L.wy, cq = L.cq, sq = L.sq, den = L.den;
        double *lg = t->legs[i];
        lg[0] = rx; lg[1] = ry; lg[2] = wx; lg[3] = wy; lg[4] = cq; lg[5] = sq; lg[6] = den;
        double j0 = wx / den;
        double j1 = wy / den;
        double j2 = (wy * rx - wx * ry) / den;
        t->J[i][0] = j0; t->J[i][1] = j1; t->J[i][2] = j2;
        double epx = -wy / l2;
        double epy = wx / l2;
        double epup = -epx * sq + epy * cq;
        double k = l1 * epup;
        double f0 = (epx - k * j0) / l2;
        double f1 = (epy - k * j1) / l2;
        double f2 = (epy * rx - epx * ry - k * j2) / l2;
        double a = -0.5 * l1 * sq;
        double b = 0.5 * l1 * cq;
        double dx0 = a * j0 + 0.5;
        double dx1 = a * j1;
        double dx2 = a * j2 - 0.5 * ry;
        double dy0 = b * j0;
        double dy1 = b * j1 + 0.5;
        double dy2 = b * j2 + 0.5 * rx;
        m00 += Ia * j0 * j0 + md * (dx0 * dx0 + dy0 * dy0) + Id * f0 * f0;
        m01 += Ia * j0 * j1 + md * (dx0 * dx1 + dy0 * dy1) + Id * f0 * f1;
        m02 += Ia * j0 * j2 + md * (dx0 * dx2 + dy0 * dy2) + Id * f0 * f2;
        m11 += Ia * j1 * j1 + md * (dx1 * dx1 + dy1 * dy1) + Id * f1 * f1;
        m12 += Ia * j1 * j2 + md * (dx1 * dx2 + dy1 * dy2) + Id * f1 * f2;
        m22 += Ia * j2 * j2 + md * (dx2 * dx2 + dy2 * dy2) + Id * f2 * f2;
        /* Convective accelerations (yddot = 0). */
        double qd = j0 * xd + j1 * yd + j2 * psid;
        double q2 = qd * qd;
        double wdx = xd - psid * ry + l1 * sq * qd;
        double wdy = yd + psid * rx - l1 * cq * qd;
        double Cddx = -p2 * rx;
        double Cddy = -p2 * ry;
        double qdd = (wx * (Cddx + l1 * cq * q2) + wy * (Cddy + l1 * sq * q2)
                      + wdx * wdx + wdy * wdy) / den;
        double Bddx = l1 * (-sq * qdd - cq * q2);
        double Bddy = l1 * (cq * qdd - sq * q2);
        double phidd = (epx * (Cddx - Bddx) + epy * (Cddy - Bddy)) / l2;
        double Ddx = 0.5 * md * (Bddx + Cddx);
        double Ddy = 0.5 * md * (Bddy + Cddy);
        double Iq = Ia * qdd;
        double Ip = Id * phidd;
        h0 += Iq * j0 + Ddx * dx0 + Ddy * dy0 + Ip * f0;
        h1 += Iq * j1 + Ddx * dx1 + Ddy * dy1 + Ip * f1;
        h2 += Iq * j2 + Ddx * dx2 + Ddy * dy2 + Ip * f2;
        if (grav) {
            double gq = half_l1_mp * (-sq * gx + cq * gy);
            G0 += gq * j0 + md * (dx0 * gx + dy0 * gy);
            G1 += gq * j1 + md * (dx1 * gx + dy1 * gy);
            G2 += gq * j2 + md * (dx2 * gx + dy2 * gy);
        }
    }
    t->M[0] = m00; t->M[1] = m01; t->M[2] = m02; t->M[3] = m11; t->M[4] = m12; t->M[5] = m22;
    t->h[0] = h0; t->h[1] = h1; t->h[2] = h2;
    t->G[0] = G0; t->G[1] = G1; t->G[2] = G2;
    return 0;
}

/* The Cholesky factor L (M = L L^T) of M = (m00, m01, m02, m11, m12, m22) as
 * (L00, L10, L20, L11, L21, L22) (model._chol3); -1 where the Python raises: a math
 * domain error of sqrt (M not positive definite), or ZeroDivisionError (a zero
 * pivot, which _chol3 or its callers divide by). */
static int
chol3(const double *M, double *L)
{
    double m00 = M[0], m01 = M[1], m02 = M[2], m11 = M[3], m12 = M[4], m22 = M[5];
    if (m00 < 0.0)
        return -1;
    double L00 = sqrt(m00);
    if (L00 == 0.0)  /* Python: ZeroDivisionError */
        return -1;
    double L10 = m01 / L00;
    double L20 = m02 / L00;
    double s11 = m11 - L10 * L10;
    if (s11 < 0.0)
        return -1;
    double L11 = sqrt(s11);
    if (L11 == 0.0)
        return -1;
    double L21 = (m12 - L20 * L10) / L11;
    double s22 = m22 - L20 * L20 - L21 * L21;
    if (s22 < 0.0)
        return -1;
    double L22 = sqrt(s22);
    if (L22 == 0.0)
        return -1;
    L[0] = L00; L[1] = L10; L[2] = L20; L[3] = L11; L[4] = L21; L[5] = L22;
    return 0;
}

/* M x = r by Cholesky (model._chol3 and model._chol_solve3); -1 where they raise. */
static int
solve_sym3(const double *M, double r0, double r1, double r2, double *x)
{
    double L[6];
    if (chol3(M, L) < 0)
        return -1;
    double L00 = L[0], L10 = L[1], L20 = L[2], L11 = L[3], L21 = L[4], L22 = L[5];
    double z0 = r0 / L00;
    double z1 = (r1 - L10 * z0) / L11;
    double z2 = (r2 - L20 * z0 - L21 * z1) / L22;
    double x2 = z2 / L22;
    double x1 = (z1 - L21 * x2) / L11;
    x[0] = (z0 - L10 * x1 - L20 * x2) / L00;
    x[1] = x1;
    x[2] = x2;
    return 0;
}

/* yddot under torques u (model._fast_accel; with friction b != 0, plant.Plant._accel). */
static int
accel(const ModelObject *m, const double *p, const double *v, const double *u, double b,
      double *out)
{
    Terms t;
    if (terms(m, p, v, &t) < 0)
        return -1;
    double r0, r1, r2;
    if (b == 0.0) {
        const double *a = t.J[0], *bb = t.J[1], *c = t.J[2], *d = t.J[3];
        r0 = a[0] * u[0] + bb[0] * u[1] + c[0] * u[2] + d[0] * u[3] + t.G[0] - t.h[0];
        r1 = a[1] * u[0] + bb[1] * u[1] + c[1] * u[2] + d[1] * u[3] + t.G[1] - t.h[1];
        r2 = a[2] * u[0] + bb[2] * u[1] + c[2] * u[2] + d[2] * u[3] + t.G[2] - t.h[2];
    } else {
        r0 = t.G[0] - t.h[0];
        r1 = t.G[1] - t.h[1];
        r2 = t.G[2] - t.h[2];
        for (int i = 0; i < 4; i++) {
            const double *j = t.J[i];
            double ui = u[i] - b * (j[0] * v[0] + j[1] * v[1] + j[2] * v[2]);
            r0 += j[0] * ui;
            r1 += j[1] * ui;
            r2 += j[2] * ui;
        }
    }
    return solve_sym3(t.M, r0, r1, r2, out);
}

/* The inverse of the symmetric 3x3 M = (m00, m01, m02, m11, m12, m22) by Cholesky,
 * n = (i00, i01, i02, i11, i12, i22) (model._inv_sym3, expression for expression);
 * -1 where the Python raises: sqrt of a negative number (math domain error) or a
 * zero pivot (ZeroDivisionError). */
static int
inv_sym3(const double *M, double *n)
{
    double L[6];
    if (chol3(M, L) < 0)
        return -1;
    double L00 = L[0], L10 = L[1], L20 = L[2], L11 = L[3], L21 = L[4], L22 = L[5];
    /* L^{-1} (lower triangular). */
    double k00 = 1.0 / L00;
    double k11 = 1.0 / L11;
    double k22 = 1.0 / L22;
    double k10 = -L10 * k00 * k11;
    double k21 = -L21 * k11 * k22;
    double k20 = -(L20 * k00 + L21 * k10) * k22;
    n[0] = k00 * k00 + k10 * k10 + k20 * k20;
    n[1] = k10 * k11 + k20 * k21;
    n[2] = k20 * k22;
    n[3] = k11 * k11 + k21 * k21;
    n[4] = k21 * k22;
    n[5] = k22 * k22;
    return 0;
}

/* The lower blocks of eq. (2)'s linearisation at X = (y, ydot) under torques u:
 * dA = da/dy, dV = da/dydot, B = B(y) and a = yddot; 0 on success, -1 where the
 * Python raises (a geometry outside the workspace, a mass matrix that is not
 * positive definite). The Python original: RobotModel._linearize_terms. */
static int
linearize(const ModelObject *m, const double *X, const double *u, double dA[3][3],
          double dV[3][3], double B[3][4], double *a)
{
    const double *y = X, *v = X + 3;
    double v0 = v[0], v1 = v[1], v2 = v[2];
    Terms t;
    if (terms(m, y, v, &t) < 0)
        return -1;
    const double *G = t.G, *h = t.h;
    double a0_ = t.J[0][0], a1_ = t.J[0][1], a2_ = t.J[0][2];
    double b0_ = t.J[1][0], b1_ = t.J[1][1], b2_ = t.J[1][2];
    double c0_ = t.J[2][0], c1_ = t.J[2][1], c2_ = t.J[2][2];
    double d0_ = t.J[3][0], d1_ = t.J[3][1], d2_ = t.J[3][2];
    double u0 = u[0], u1 = u[1], u2 = u[2], u3 = u[3];
    /* Mbar^{-1} (symmetric) from the Cholesky factor, applied to 11 vectors below. */
    double n[6];
    if (inv_sym3(t.M, n) < 0)
        return -1;
    double n00 = n[0], n01 = n[1], n02 = n[2], n11 = n[3], n12 = n[4], n22 = n[5];
    double r0 = a0_ * u0 + b0_ * u1 + c0_ * u2 + d0_ * u3 + G[0] - h[0];
    double r1 = a1_ * u0 + b1_ * u1 + c1_ * u2 + d1_ * u3 + G[1] - h[1];
    double r2 = a2_ * u0 + b2_ * u1 + c2_ * u2 + d2_ * u3 + G[2] - h[2];
    double a0 = n00 * r0 + n01 * r1 + n02 * r2;
    double a1 = n01 * r0 + n11 * r1 + n12 * r2;
    double a2 = n02 * r0 + n12 * r1 + n22 * r2;
    double l1 = m->l1, l2 = m->l2;
    double il2 = 1.0 / l2;
    double il2sq = il2 * il2;
    double Ia = m->Ia, md = m->md, Id = m->Id;
    double qmd = 0.25 * md;
    double qmdl = qmd * l1 * l1;                    /* (m_d l1/2) (l1/2) */
    double gx = m->gx, gy = m->gy;
    double hmp = 0.5 * l1 * m->mp;
    double p2 = v2 * v2;
    /* Sums over legs of dPhi/dy_k (Y{k}{i}) and dPhi/dydot_j (V{j}{i}). */
    double Y00 = 0.0, Y01 = 0.0, Y02 = 0.0, Y10 = 0.0, Y11 = 0.0, Y12 = 0.0;
    double Y20 = 0.0, Y21 = 0.0, Y22 = 0.0;
    double V00 = 0.0, V01 = 0.0, V02 = 0.0, V10 = 0.0, V11 = 0.0, V12 = 0.0;
    double V20 = 0.0, V21 = 0.0, V22 = 0.0;
    for (int i = 0; i < 4; i++) {
        const double *lg = t.legs[i];
        double rx = lg[0], ry = lg[1], wx = lg[2], wy = lg[3], cq = lg[4], sq = lg[5];
        double den = lg[6];
        double j0 = t.J[i][0], j1 = t.J[i][1], j2 = t.J[i][2];
        double ui = u[i];
        double idn = 1.0 / den;
        double l1s = l1 * sq;
        double l1c = l1 * cq;
        /* w_k' = dw/dy_k = dC/dy_k - l1 u_p J_k, u_p = (-sin q, cos q). */
        double w0x = 1.0 + l1s * j0;
        double w0y = -l1c * j0;
        double w1x = l1s * j1;
        double w1y = 1.0 - l1c * j1;
        double w2x = -ry + l1s * j2;
        double w2y = rx - l1c * j2;
        double wu = wx * cq + wy * sq;              /* w . u */
        double cwu = l1 * wu;
        /* H_q(e_k, e_j), symmetric. */
        double H00 = (cwu * j0 * j0 + w0x * w0x + w0y * w0y) * idn;
        double H01 = (cwu * j0 * j1 + w0x * w1x + w0y * w1y) * idn;
        double H02 = (cwu * j0 * j2 + w0x * w2x + w0y * w2y) * idn;
        double H11 = (cwu * j1 * j1 + w1x * w1x + w1y * w1y) * idn;
        double H12 = (cwu * j1 * j2 + w1x * w2x + w1y * w2y) * idn;
        double H22 = (cwu * j2 * j2 + w2x * w2x + w2y * w2y - (wx * rx + wy * ry)) * idn;
        /* H_q(e_k, ydot), H_q(e_k, a), H_q(ydot, ydot); qdot; wdot. */
        double Hv0 = H00 * v0 + H01 * v1 + H02 * v2;
        double Hv1 = H01 * v0 + H11 * v1 + H12 * v2;
        double Hv2 = H02 * v0 + H12 * v1 + H22 * v2;
        double Hvv = Hv0 * v0 + Hv1 * v1 + Hv2 * v2;
        double Ha0 = H00 * a0 + H01 * a1 + H02 * a2;
        double Ha1 = H01 * a0 + H11 * a1 + H12 * a2;
        double Ha2 = H02 * a0 + H12 * a1 + H22 * a2;
        double qd = j0 * v0 + j1 * v1 + j2 * v2;
        double q2 = qd * qd;
        double wdx = w0x * v0 + w1x * v1 + w2x * v2;
        double wdy = w0y * v0 + w1y * v1 + w2y * v2;
        /* Body accelerations of the actual motion (ydot, a). */
        double qdd = j0 * a0 + j1 * a1 + j2 * a2 + Hvv;
        double Bddx = l1 * (-sq * qdd - cq * q2);
        double Bddy = l1 * (cq * qdd - sq * q2);
        double Cddx = a0 - a2 * ry - p2 * rx;
        double Cddy = a1 + a2 * rx - p2 * ry;
        double Wx = Cddx - Bddx;                    /* wddot */
        double Wy = Cddy - Bddy;
        double epx = -wy * il2;
        double epy = wx * il2;
        double phidd = (epx * Wx + epy * Wy) * il2;
        /* Residual forces: on q (with the proximal weight), on D, on phi. */
        double Fq = ui + hmp * (cq * gy - sq * gx) - Ia * qdd;
        double FDx = md * (gx - 0.5 * (Bddx + Cddx));
        double FDy = md * (gy - 0.5 * (Bddy + Cddy));
        double Fp = -Id * phidd;
        /* d(J^T F)/dy_k at fixed F = alpha H_q + beta J J^T + gamma (psi, psi). */
        double alpha = Fq + 0.5 * l1 * (cq * FDy - sq * FDx) - Fp * l1 * wu * il2sq;
        double beta = (-0.5 * l1 * (cq * FDx + sq * FDy) - Fp * den * il2sq
                       - hmp * (cq * gx + sq * gy));
        double gamma = -0.5 * (rx * FDx + ry * FDy) - Fp * (wx * ry - wy * rx) * il2sq;
        /* The generalised force of a perturbation of the leg's body accelerations
         * (xq, xB, xC, xphi): xq GS + s2 G2 + cross Gp - q2 J_k G1 (see the Python). */
        double kk = cwu * il2;                      /* l1 e_p . u_p */
        double Idf0 = Id * (epx - kk * j0) * il2;   /* I_d J_phi */
        double Idf1 = Id * (epy - kk * j1) * il2;
        double Idf2 = Id * (epy * rx - epx * ry - kk * j2) * il2;
        double c1 = cwu * il2sq;
        double c2 = den * il2sq;
        double ql = qmd * l1;
        double rup = rx * cq + ry * sq;             /* r x u_p */
        double ru = rx * sq - ry * cq;              /* r x u */
        double G10 = qmdl * j0 - ql * sq - c1 * Idf0;
        double G11 = qmdl * j1 + ql * cq - c1 * Idf1;
        double G12 = qmdl * j2 + ql * rup - c1 * Idf2;
        double GS0 = Ia * j0 + G10;
        double GS1 = Ia * j1 + G11;
        double GS2 = Ia * j2 + G12;
        double G20 = -ql * cq - c2 * Idf0;
        double G21 = -ql * sq - c2 * Idf1;
        double G22 = -ql * ru - c2 * Idf2;
        double Gp0 = Idf0 * il2sq;
        double Gp1 = Idf1 * il2sq;
        double Gp2 = Idf2 * il2sq;
        /* alpha H_q(e_k, .) + beta J_k J plus the -q2 J_k G1 part of the force. */
        double BJ0 = beta * j0 + q2 * G10;
        double BJ1 = beta * j1 + q2 * G11;
        double BJ2 = beta * j2 + q2 * G12;
        /* d/dy_k of H_q(ydot, ydot) = N / den: dN_k and d den_k (k = 0, 1, 2). */
        double wup = den / l1;                      /* w . u_p */
        double cq2 = 2.0 * cwu * qd - 2.0 * l1 * (wdy * cq - wdx * sq);
        double l1qd2 = 2.0 * l1 * qd * (wdx * cq + wdy * sq);
        double l1q2 = l1 * q2;
        double p2rx = p2 * rx, p2ry = p2 * ry;
        double dN0 = -(w0x * p2rx + w0y * p2ry) + l1q2 * (cq + wup * j0) + cq2 * Hv0
                     + l1qd2 * j0;
        double dN1 = -(w1x * p2rx + w1y * p2ry) + l1q2 * (sq + wup * j1) + cq2 * Hv1
                     + l1qd2 * j1;
        double dN2 = (-(w2x * p2rx + w2y * p2ry) + l1q2 * (ru + wup * j2)
                      + cq2 * Hv2 + l1qd2 * j2
                      + p2 * (wx * ry - wy * rx) - 2.0 * v2 * (wdx * rx + wdy * ry));
        double lw = l1 + wu;
        double qd2 = 2.0 * qd;
        /* k = 0, 1, 2: S = d/dy_k of the body accelerations at fixed (ydot, a). */
        double Sq = Ha0 + (dN0 + Hvv * l1 * (sq + lw * j0)) * idn;
        double s2 = j0 * qdd + qd2 * Hv0;
        double cr = w0x * Wy - w0y * Wx;
        Y00 += alpha * H00 + j0 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0;
        Y01 += alpha * H01 + j0 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1;
        Y02 += alpha * H02 + j0 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2;
        Sq = Ha1 + (dN1 - Hvv * l1 * (cq - lw * j1)) * idn;
        s2 = j1 * qdd + qd2 * Hv1;
        cr = w1x * Wy - w1y * Wx;
        Y10 += alpha * H01 + j1 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0;
        Y11 += alpha * H11 + j1 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1;
        Y12 += alpha * H12 + j1 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2;
        Sq = Ha2 + (dN2 - Hvv * l1 * (rup - lw * j2)) * idn;
        s2 = j2 * qdd + qd2 * Hv2;
        cr = w2x * Wy - w2y * Wx;
        /* psi moves C too: S_C = dC''/dpsi = (-a2 rx + p2 ry, -a2 ry - p2 rx). */
        double SCx = p2ry - a2 * rx;
        double SCy = -a2 * ry - p2rx;
        double e = ql * (cq * SCy - sq * SCx);      /* (m_d l1/4) u_p . S_C */
        double f = (epx * SCx + epy * SCy) * il2;   /* e_p . S_C / l2 */
        Y20 += (alpha * H02 + j2 * BJ0 - Sq * GS0 - s2 * G20 - cr * Gp0
                - e * j0 - qmd * SCx - Idf0 * f);
        Y21 += (alpha * H12 + j2 * BJ1 - Sq * GS1 - s2 * G21 - cr * Gp1
                - e * j1 - qmd * SCy - Idf1 * f);
        Y22 += (alpha * H22 + j2 * BJ2 - Sq * GS2 - s2 * G22 - cr * Gp2
                - e * j2 - qmd * (rx * SCy - ry * SCx) - Idf2 * f + gamma);
        /* j = 0, 1, 2: d/dydot_j of the body accelerations; for psi also x_C = -2 psidot r. */
        double x0 = 2.0 * Hv0;
        double s0 = qd2 * j0;
        V00 -= x0 * GS0 + s0 * G20;
        V01 -= x0 * GS1 + s0 * G21;
        V02 -= x0 * GS2 + s0 * G22;
        x0 = 2.0 * Hv1;
        s0 = qd2 * j1;
        V10 -= x0 * GS0 + s0 * G20;
        V11 -= x0 * GS1 + s0 * G21;
        V12 -= x0 * GS2 + s0 * G22;
        x0 = 2.0 * Hv2;
        s0 = qd2 * j2;
        double m2v = -2.0 * v2;
        e = ql * m2v * (cq * ry - sq * rx);         /* (m_d l1/4) u_p . x_C */
        f = m2v * (epx * rx + epy * ry) * il2;      /* e_p . x_C / l2 */
        V20 -= x0 * GS0 + s0 * G20 + e * j0 + qmd * m2v * rx + Idf0 * f;
        V21 -= x0 * GS1 + s0 * G21 + e * j1 + qmd * m2v * ry + Idf1 * f;
        V22 -= x0 * GS2 + s0 * G22 + e * j2 + Idf2 * f;
    }
    /* Mbar^{-1} times the columns: row i of each result, n_i. = row i of Mbar^{-1}. */
    const double rows[3][3] = {{n00, n01, n02}, {n01, n11, n12}, {n02, n12, n22}};
    for (int i = 0; i < 3; i++) {
        double m0 = rows[i][0], m1 = rows[i][1], m2 = rows[i][2];
        dA[i][0] = m0 * Y00 + m1 * Y01 + m2 * Y02;
        dA[i][1] = m0 * Y10 + m1 * Y11 + m2 * Y12;
        dA[i][2] = m0 * Y20 + m1 * Y21 + m2 * Y22;
        dV[i][0] = m0 * V00 + m1 * V01 + m2 * V02;
        dV[i][1] = m0 * V10 + m1 * V11 + m2 * V12;
        dV[i][2] = m0 * V20 + m1 * V21 + m2 * V22;
        B[i][0] = m0 * a0_ + m1 * a1_ + m2 * a2_;
        B[i][1] = m0 * b0_ + m1 * b1_ + m2 * b2_;
        B[i][2] = m0 * c0_ + m1 * c1_ + m2 * c2_;
        B[i][3] = m0 * d0_ + m1 * d1_ + m2 * d2_;
    }
    a[0] = a0;
    a[1] = a1;
    a[2] = a2;
    return 0;
}

/* ------------------------------------------------------------ argument helpers */
static int
read_floats(PyObject *seq, double *out, Py_ssize_t n, const char *name)
{
    PyObject *fast = PySequence_Fast(seq, name);
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd entries, got %zd", name, n,
                     PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(items[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* Read seq, min_rows to max_rows rows of cols floats each, into out (row-major);
 * the number of rows, or -1 with the error set. */
static Py_ssize_t
read_rows(PyObject *seq, double *out, Py_ssize_t min_rows, Py_ssize_t max_rows,
          Py_ssize_t cols, const char *name)
{
    PyObject *rows = PySequence_Fast(seq, name);
    if (rows == NULL)
        return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(rows);
    if (n < min_rows || n > max_rows) {
        Py_DECREF(rows);
        if (min_rows == max_rows)
            PyErr_Format(PyExc_ValueError, "%s must have %zd rows, got %zd", name, min_rows, n);
        else
            PyErr_Format(PyExc_ValueError, "%s must have %zd to %zd rows, got %zd", name,
                         min_rows, max_rows, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (read_floats(PySequence_Fast_GET_ITEM(rows, i), out + i * cols, cols, "row") < 0) {
            Py_DECREF(rows);
            return -1;
        }
    }
    Py_DECREF(rows);
    return n;
}

static PyObject *
tuple3(const double *x)
{
    return Py_BuildValue("(ddd)", x[0], x[1], x[2]);
}

/* The rows dq/dy Jq as Python gives them: a list of 4 tuples of 3 floats. */
static PyObject *
jq_value(const double J[4][3])
{
    return Py_BuildValue("[(ddd)(ddd)(ddd)(ddd)]", J[0][0], J[0][1], J[0][2], J[1][0],
                         J[1][1], J[1][2], J[2][0], J[2][1], J[2][2], J[3][0], J[3][1],
                         J[3][2]);
}

/* -------------------------------------------------------------------- methods */
static int
Model_init(ModelObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *params;
    if (!PyArg_ParseTuple(args, "O", &params))
        return -1;
    double v[NPARAM];
    if (read_floats(params, v, NPARAM, "params") < 0)
        return -1;
    self->l1 = v[0]; self->l2 = v[1]; self->Ia = v[2]; self->md = v[3]; self->Id = v[4];
    self->mE = v[5]; self->IE = v[6]; self->gx = v[7]; self->gy = v[8];
    self->den_min = v[9]; self->mp = v[10];
    for (int i = 0; i < 4; i++) {
        const double *lg = v + 11 + 5 * i;
        self->Ax[i] = lg[0]; self->Ay[i] = lg[1]; self->cx[i] = lg[2]; self->cy[i] = lg[3];
        self->mode[i] = lg[4];
    }
    return 0;
}

PyDoc_STRVAR(terms_doc,
"terms(pose, velocity, legs=None) -> (Jq, Mv, h, G) or None\n\n"
"RobotModel._fast_terms: Jq a list of 4 tuples of 3 floats, Mv a tuple of 6, h and G\n"
"tuples of 3. legs, a list, receives each leg's (rx, ry, wx, wy, cos q, sin q, den).\n"
"None (legs untouched) where a leg is out of reach or singular.");

static PyObject *
Model_terms(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 2 || nargs > 3) {
        PyErr_SetString(PyExc_TypeError, "terms(pose, velocity, legs=None)");
        return NULL;
    }
    double p[3], v[3];
    if (read_floats(args[0], p, 3, "pose") < 0 || read_floats(args[1], v, 3, "velocity") < 0)
        return NULL;
    PyObject *legs = nargs == 3 ? args[2] : Py_None;
    if (legs != Py_None && !PyList_Check(legs)) {
        PyErr_SetString(PyExc_TypeError, "legs must be a list or None");
        return NULL;
    }
    Terms t;
    if (terms(self, p, v, &t) < 0)
        Py_RETURN_NONE;
    if (legs != Py_None) {
        for (int i = 0; i < 4; i++) {
            const double *lg = t.legs[i];
            PyObject *item = Py_BuildValue("(ddddddd)", lg[0], lg[1], lg[2], lg[3], lg[4],
                                           lg[5], lg[6]);
            if (item == NULL || PyList_Append(legs, item) < 0) {
                Py_XDECREF(item);
                return NULL;
            }
            Py_DECREF(item);
        }
    }
    PyObject *J = jq_value((const double (*)[3])t.J);
    if (J == NULL)
        return NULL;
    return Py_BuildValue("(N(dddddd)(ddd)(ddd))", J, t.M[0], t.M[1], t.M[2], t.M[3], t.M[4],
                         t.M[5], t.h[0], t.h[1], t.h[2], t.G[0], t.G[1], t.G[2]);
}

PyDoc_STRVAR(accel_doc,
"accel(pose, velocity, torque, friction=0.0) -> tuple of 3 floats or None\n\n"
"RobotModel._fast_accel (friction 0) or Plant._accel (viscous drive friction\n"
"[N m s/rad]); None outside the workspace or for a mass matrix that is not\n"
"positive definite.");

static PyObject *
Model_accel(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 3 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "accel(pose, velocity, torque, friction=0.0)");
        return NULL;
    }
    double p[3], v[3], u[4], out[3], b = 0.0;
    if (read_floats(args[0], p, 3, "pose") < 0 || read_floats(args[1], v, 3, "velocity") < 0
            || read_floats(args[2], u, 4, "torque") < 0)
        return NULL;
    if (nargs == 4) {
        b = PyFloat_AsDouble(args[3]);
        if (b == -1.0 && PyErr_Occurred())
            return NULL;
    }
    if (accel(self, p, v, u, b, out) < 0)
        Py_RETURN_NONE;
    return tuple3(out);
}

PyDoc_STRVAR(rk4_doc,
"rk4(pose, velocity, torque, h, substeps, friction=0.0) -> (pose, velocity) or None\n\n"
"Plant.step without backlash: `substeps` classical RK4 steps of h [s] on\n"
"X = (y, ydot), the torques held; lists of 3 floats. None where an evaluation\n"
"left the workspace (the caller repeats the step in Python for its error).");

static PyObject *
Model_rk4(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 5 || nargs > 6) {
        PyErr_SetString(PyExc_TypeError,
                        "rk4(pose, velocity, torque, h, substeps, friction=0.0)");
        return NULL;
    }
    double y[3], yd[3], u[4], b = 0.0;
    if (read_floats(args[0], y, 3, "pose") < 0 || read_floats(args[1], yd, 3, "velocity") < 0
            || read_floats(args[2], u, 4, "torque") < 0)
        return NULL;
    double h = PyFloat_AsDouble(args[3]);
    if (h == -1.0 && PyErr_Occurred())
        return NULL;
    long substeps = PyLong_AsLong(args[4]);
    if (substeps == -1 && PyErr_Occurred())
        return NULL;
    if (nargs == 6) {
        b = PyFloat_AsDouble(args[5]);
        if (b == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double a1[3], a2[3], a3[3], a4[3], y2[3], v2[3], y3[3], v3[3], y4[3], v4[3];
    for (long s = 0; s < substeps; s++) {
        /* Classical RK4 on X = (y, ydot), torques held (zero-order hold). */
        if (accel(self, y, yd, u, b, a1) < 0)
            Py_RETURN_NONE;
        for (int i = 0; i < 3; i++) {
            y2[i] = y[i] + 0.5 * h * yd[i];
            v2[i] = yd[i] + 0.5 * h * a1[i];
        }
        if (accel(self, y2, v2, u, b, a2) < 0)
            Py_RETURN_NONE;
        for (int i = 0; i < 3; i++) {
            y3[i] = y[i] + 0.5 * h * v2[i];
            v3[i] = yd[i] + 0.5 * h * a2[i];
        }
        if (accel(self, y3, v3, u, b, a3) < 0)
            Py_RETURN_NONE;
        for (int i = 0; i < 3; i++) {
            y4[i] = y[i] + h * v3[i];
            v4[i] = yd[i] + h * a3[i];
        }
        if (accel(self, y4, v4, u, b, a4) < 0)
            Py_RETURN_NONE;
        for (int i = 0; i < 3; i++) {
            double yn = y[i] + h / 6.0 * (yd[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]);
            yd[i] = yd[i] + h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]);
            y[i] = yn;
        }
    }
    return Py_BuildValue("([ddd][ddd])", y[0], y[1], y[2], yd[0], yd[1], yd[2]);
}

/* Drive angles q and dq/dy rows J at pose p (model._fast_kin); -1 where a leg is out of
 * reach or singular. */
static int
kin(const ModelObject *m, const double *p, double *qs, double J[4][3])
{
    double psi = p[2];
    double cs = cos(psi), sn = sin(psi);
    for (int i = 0; i < 4; i++) {
        Leg L;
        if (leg_at(m, i, p[0], p[1], cs, sn, &L) < 0)
            return -1;
        qs[i] = L.q;
        J[i][0] = L.wx / L.den;
        J[i][1] = L.wy / L.den;
        J[i][2] = (L.wy * L.rx - L.wx * L.ry) / L.den;
    }
    return 0;
}

/* Least-squares x of J x = r, n rows, by the normal equations (model._lstsq3); -1 where
 * the Python raises. */
static int
lstsq3(const double (*J)[3], const double *r, Py_ssize_t n, double *x)
{
    double N[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, g0 = 0.0, g1 = 0.0, g2 = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double a = J[i][0], b = J[i][1], c = J[i][2], v = r[i];
        N[0] += a * a; N[1] += a * b; N[2] += a * c;
        N[3] += b * b; N[4] += b * c; N[5] += c * c;
        g0 += a * v; g1 += b * v; g2 += c * v;
    }
    return solve_sym3(N, g0, g1, g2, x);
}

/* Python's float modulo (CPython's float_rem), w != 0. */
static double
py_mod(double v, double w)
{
    double mod = fmod(v, w);
    if (mod != 0.0) {
        if ((w < 0.0) != (mod < 0.0))
            mod += w;
    } else {
        mod = copysign(0.0, w);
    }
    return mod;
}

PyDoc_STRVAR(kin_doc,
"kin(pose) -> (q, Jq) or None\n\n"
"RobotModel._fast_kin: the drive angles q (a list of 4 floats) and the rows of\n"
"dq/dy Jq (a list of 4 tuples of 3 floats) at pose (3 floats). None where a leg\n"
"is out of reach or singular.");

static PyObject *
Model_kin(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 1) {
        PyErr_SetString(PyExc_TypeError, "kin(pose)");
        return NULL;
    }
    double p[3], qs[4], J[4][3];
    if (read_floats(args[0], p, 3, "pose") < 0)
        return NULL;
    if (kin(self, p, qs, J) < 0)
        Py_RETURN_NONE;
    return Py_BuildValue("([dddd]N)", qs[0], qs[1], qs[2], qs[3], jq_value(J));
}

PyDoc_STRVAR(pose_fit_doc,
"pose_fit(qm, y, tol, max_iter, kin=None) -> (pose, Jq or None) or None\n\n"
"RobotModel._pose_fit: Gauss-Newton from the start pose y (3 floats) to the drive\n"
"angles qm (4 floats); kin = (q, Jq) at y when computed ahead. None wherever the\n"
"Python raises (an iteration out of the workspace, no convergence, inconsistent\n"
"angles, a rank-deficient Jacobian) and where its RMS check is within 1e-9 of\n"
"its bound (Python 3.12's sum() rounds otherwise): the Python path then decides.");

static PyObject *
Model_pose_fit(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 4 || nargs > 5) {
        PyErr_SetString(PyExc_TypeError, "pose_fit(qm, y, tol, max_iter, kin=None)");
        return NULL;
    }
    double qm[4], y[3], q[4], J[4][3], res[4];
    if (read_floats(args[0], qm, 4, "qm") < 0 || read_floats(args[1], y, 3, "y") < 0)
        return NULL;
    double tol = PyFloat_AsDouble(args[2]);
    if (tol == -1.0 && PyErr_Occurred())
        return NULL;
    long max_iter = PyLong_AsLong(args[3]);
    if (max_iter == -1 && PyErr_Occurred())
        return NULL;
    int have_kin = nargs == 5 && args[4] != Py_None;
    if (have_kin) {
        PyObject *k = args[4];
        if (!PyTuple_Check(k) || PyTuple_GET_SIZE(k) != 2) {
            PyErr_SetString(PyExc_TypeError, "kin must be a (q, Jq) tuple or None");
            return NULL;
        }
        if (read_floats(PyTuple_GET_ITEM(k, 0), q, 4, "kin q") < 0)
            return NULL;
        if (read_rows(PyTuple_GET_ITEM(k, 1), &J[0][0], 4, 4, 3, "kin Jq") < 0)
            return NULL;
    }
    const double pi = 3.141592653589793, two_pi = 2.0 * pi;   /* np.pi, 2.0 * np.pi */
    double step_max = INFINITY;
    long it;
    for (it = 0; it < max_iter; it++) {     /* the Python's loop, expression by expression */
        if (!have_kin && kin(self, y, q, J) < 0)
            Py_RETURN_NONE;                 /* the iteration left the workspace */
        have_kin = 0;
        for (int i = 0; i < 4; i++)
            res[i] = py_mod(q[i] - qm[i] + pi, two_pi) - pi;
        double d[3];
        if (lstsq3((const double (*)[3])J, res, 4, d) < 0)
            Py_RETURN_NONE;
        y[0] = y[0] - d[0];
        y[1] = y[1] - d[1];
        y[2] = y[2] - d[2];
        double a0 = fabs(d[0]), a1 = fabs(d[1]), a2 = fabs(d[2]);
        step_max = a0;                      /* Python's max(): the first unless a later is > */
        if (a1 > step_max)
            step_max = a1;
        if (a2 > step_max)
            step_max = a2;
        if (step_max < tol)
            break;
    }
    if (it == max_iter && max_iter > 0 && step_max > 1e-9)
        Py_RETURN_NONE;                     /* did not converge */
    if (max_iter <= 0)
        Py_RETURN_NONE;                     /* the Python: res undefined */
    double ss = res[0] * res[0] + res[1] * res[1] + res[2] * res[2] + res[3] * res[3];
    double rms = sqrt(ss / 4.0);
    if (!(rms <= 1e-3 * (1.0 - 1e-9)))
        Py_RETURN_NONE;                     /* inconsistent, or too near the bound to say */
    PyObject *pose = Py_BuildValue("[ddd]", y[0], y[1], y[2]);
    if (pose == NULL)
        return NULL;
    PyObject *Jq;
    if (step_max < tol) {
        Jq = jq_value((const double (*)[3])J);
        if (Jq == NULL) {
            Py_DECREF(pose);
            return NULL;
        }
    } else {
        Jq = Py_NewRef(Py_None);
    }
    return Py_BuildValue("(NN)", pose, Jq);
}

PyDoc_STRVAR(linearize_doc,
"linearize(X, u) -> (dA, dV, B, a) or None\n\n"
"RobotModel._linearize_terms at the state X (6 floats: pose, velocity) under the\n"
"torques u (4 floats): dA = da/dy and dV = da/dydot lists of 3 lists of 3 floats,\n"
"B = B(y) a list of 3 lists of 4, a = yddot a list of 3. None outside the workspace\n"
"or for a mass matrix that is not positive definite.");

static PyObject *
Model_linearize(ModelObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "linearize(X, u)");
        return NULL;
    }
    double X[6], u[4];
    if (read_floats(args[0], X, 6, "X") < 0 || read_floats(args[1], u, 4, "u") < 0)
        return NULL;
    double dA[3][3], dV[3][3], B[3][4], a[3];
    if (linearize(self, X, u, dA, dV, B, a) < 0)
        Py_RETURN_NONE;
    return Py_BuildValue("([[ddd][ddd][ddd]][[ddd][ddd][ddd]][[dddd][dddd][dddd]][ddd])",
                         dA[0][0], dA[0][1], dA[0][2], dA[1][0], dA[1][1], dA[1][2],
                         dA[2][0], dA[2][1], dA[2][2],
                         dV[0][0], dV[0][1], dV[0][2], dV[1][0], dV[1][1], dV[1][2],
                         dV[2][0], dV[2][1], dV[2][2],
                         B[0][0], B[0][1], B[0][2], B[0][3], B[1][0], B[1][1], B[1][2],
                         B[1][3], B[2][0], B[2][1], B[2][2], B[2][3],
                         a[0], a[1], a[2]);
}

static PyMethodDef Model_methods[] = {
    {"terms", (PyCFunction)(void (*)(void))Model_terms, METH_FASTCALL, terms_doc},
    {"accel", (PyCFunction)(void (*)(void))Model_accel, METH_FASTCALL, accel_doc},
    {"rk4", (PyCFunction)(void (*)(void))Model_rk4, METH_FASTCALL, rk4_doc},
    {"linearize", (PyCFunction)(void (*)(void))Model_linearize, METH_FASTCALL,
     linearize_doc},
    {"kin", (PyCFunction)(void (*)(void))Model_kin, METH_FASTCALL, kin_doc},
    {"pose_fit", (PyCFunction)(void (*)(void))Model_pose_fit, METH_FASTCALL, pose_fit_doc},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject ModelType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "redpar_ros._dynamics.Model",
    .tp_doc = PyDoc_STR("Model(params): the robot's constants (31 floats, SI) for the C path."),
    .tp_basicsize = sizeof(ModelObject),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Model_init,
    .tp_methods = Model_methods,
};

PyDoc_STRVAR(lstsq3_doc,
"lstsq3(J, r) -> (x0, x1, x2) or None\n\n"
"model._lstsq3: the least-squares x of J x = r by the normal equations, J 1 to 16\n"
"rows of 3 floats, r as many floats. None where the Python raises (J not of full\n"
"column rank).");

static PyObject *
dyn_lstsq3(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "lstsq3(J, r)");
        return NULL;
    }
    double J[16][3], r[16], x[3];
    Py_ssize_t n = read_rows(args[0], &J[0][0], 1, 16, 3, "J");
    if (n < 0)
        return NULL;
    if (read_floats(args[1], r, n, "r") < 0)
        return NULL;
    if (lstsq3((const double (*)[3])J, r, n, x) < 0)
        Py_RETURN_NONE;
    return tuple3(x);
}

PyDoc_STRVAR(min_norm_null_doc,
"min_norm_null(A, b) -> (u0, n) or None\n\n"
"controllers.redundancy.min_norm_and_null_floats: the minimum-norm u0 of A u = b\n"
"and the unit null vector n of A (3 rows of 4 floats; b 3 floats) by Householder\n"
"reflections, lists of 4 floats. None where the Python raises (A rank deficient).");

static PyObject *
dyn_min_norm_null(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "min_norm_null(A, b)");
        return NULL;
    }
    double A[3][4], b[3];
    if (read_rows(args[0], &A[0][0], 3, 3, 4, "A") < 0 || read_floats(args[1], b, 3, "b") < 0)
        return NULL;
    const double *c0 = A[0], *c1 = A[1], *c2 = A[2];
    /* the Python, line by line: reflection 0 on rows 0..3 */
    double x0 = c0[0], x1 = c0[1], x2 = c0[2], x3 = c0[3];
    double nrm = sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3);
    double r00 = x0 >= 0.0 ? -nrm : nrm;
    double v0[4] = {x0 - r00, x1, x2, x3};
    double vv = v0[0] * v0[0] + x1 * x1 + x2 * x2 + x3 * x3;
    double t0 = vv > 0.0 ? 2.0 / vv : 0.0;
    double s = t0 * (v0[0] * c1[0] + x1 * c1[1] + x2 * c1[2] + x3 * c1[3]);
    double n1[4] = {c1[0] - s * v0[0], c1[1] - s * x1, c1[2] - s * x2, c1[3] - s * x3};
    s = t0 * (v0[0] * c2[0] + x1 * c2[1] + x2 * c2[2] + x3 * c2[3]);
    double n2[4] = {c2[0] - s * v0[0], c2[1] - s * x1, c2[2] - s * x2, c2[3] - s * x3};
    double r01 = n1[0], r02 = n2[0];
    /* reflection 1 on rows 1..3 */
    x1 = n1[1]; x2 = n1[2]; x3 = n1[3];
    nrm = sqrt(x1 * x1 + x2 * x2 + x3 * x3);
    double r11 = x1 >= 0.0 ? -nrm : nrm;
    double w1 = x1 - r11;
    vv = w1 * w1 + x2 * x2 + x3 * x3;
    double t1 = vv > 0.0 ? 2.0 / vv : 0.0;
    double v1[3] = {w1, x2, x3};
    s = t1 * (w1 * n2[1] + x2 * n2[2] + x3 * n2[3]);
    double m2[4] = {n2[0], n2[1] - s * w1, n2[2] - s * x2, n2[3] - s * x3};
    double r12 = m2[1];
    /* reflection 2 on rows 2..3 */
    x2 = m2[2]; x3 = m2[3];
    nrm = sqrt(x2 * x2 + x3 * x3);
    double r22 = x2 >= 0.0 ? -nrm : nrm;
    double w2 = x2 - r22;
    vv = w2 * w2 + x3 * x3;
    double t2 = vv > 0.0 ? 2.0 / vv : 0.0;
    double d0 = fabs(r00), d1 = fabs(r11), d2 = fabs(r22);
    double dmax = d0, dmin = d0;           /* Python's max() and min(): the first unless ... */
    if (d1 > dmax)
        dmax = d1;
    if (d2 > dmax)
        dmax = d2;
    if (d1 < dmin)
        dmin = d1;
    if (d2 < dmin)
        dmin = d2;
    if (!(dmin > 1e-12 * dmax) || !isfinite(dmax))
        Py_RETURN_NONE;                    /* rank deficient: the Python raises */
    double z0 = b[0] / r00;
    double z1 = (b[1] - r01 * z0) / r11;
    double z2 = (b[2] - r02 * z0 - r12 * z1) / r22;
    double u[4] = {z0, z1, z2, 0.0}, n[4] = {0.0, 0.0, 0.0, 1.0};
    double *vecs[2] = {u, n};
    for (int k = 0; k < 2; k++) {
        double *vec = vecs[k];
        s = t2 * (w2 * vec[2] + x3 * vec[3]);
        vec[2] -= s * w2;
        vec[3] -= s * x3;
        s = t1 * (v1[0] * vec[1] + v1[1] * vec[2] + v1[2] * vec[3]);
        vec[1] -= s * v1[0];
        vec[2] -= s * v1[1];
        vec[3] -= s * v1[2];
        s = t0 * (v0[0] * vec[0] + v0[1] * vec[1] + v0[2] * vec[2] + v0[3] * vec[3]);
        vec[0] -= s * v0[0];
        vec[1] -= s * v0[1];
        vec[2] -= s * v0[2];
        vec[3] -= s * v0[3];
    }
    return Py_BuildValue("([dddd][dddd])", u[0], u[1], u[2], u[3], n[0], n[1], n[2], n[3]);
}

static PyMethodDef dynamics_functions[] = {
    {"lstsq3", (PyCFunction)(void (*)(void))dyn_lstsq3, METH_FASTCALL, lstsq3_doc},
    {"min_norm_null", (PyCFunction)(void (*)(void))dyn_min_norm_null, METH_FASTCALL,
     min_norm_null_doc},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef dynamics_module = {
    PyModuleDef_HEAD_INIT, "_dynamics",
    "The scalar hot path of redpar_ros.model in C (optional; same floats as the Python).",
    -1, dynamics_functions, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC
PyInit__dynamics(void)
{
    if (PyType_Ready(&ModelType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&dynamics_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&ModelType);
    if (PyModule_AddObject(mod, "Model", (PyObject *)&ModelType) < 0) {
        Py_DECREF(&ModelType);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
