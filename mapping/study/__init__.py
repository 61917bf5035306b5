"""The paper's landmark study: landmark UKF-SLAM, EKF-SLAM and the four experiments."""
